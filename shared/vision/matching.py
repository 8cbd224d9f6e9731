"""Descriptor matching with Lowe's ratio test, sorted best-first for PROSAC."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Matches:
    """Putative correspondences, best first (ascending ``ratio``): row i pairs
    ``desc_a[idx_a[i]]`` with ``desc_b[idx_b[i]]``; ``distance`` (N,) float32 descriptor
    distance; ``ratio`` (N,) float32 best / second-best distance."""

    idx_a: np.ndarray
    idx_b: np.ndarray
    distance: np.ndarray
    ratio: np.ndarray

    def __len__(self) -> int:
        return int(self.idx_a.shape[0])


def _empty() -> Matches:
    z = np.zeros(0, np.int64)
    return Matches(z, z.copy(), np.zeros(0, np.float32), np.zeros(0, np.float32))


def match(
    desc_a: np.ndarray, desc_b: np.ndarray, *, ratio: float = 0.8, mutual: bool = False
) -> Matches:
    """Match every row of ``desc_a`` (Na, D) to its nearest row of ``desc_b`` (Nb, D) and keep
    it when nearest/second-nearest < ``ratio``. Euclidean distance for float descriptors,
    Hamming for uint8 (binary) ones. ``mutual``: also require a to be b's nearest neighbour.
    Ties in the ratio keep the order of ``desc_a``, so the result is deterministic."""
    if desc_a.ndim != 2 or desc_b.ndim != 2 or desc_a.shape[1] != desc_b.shape[1]:
        raise ValueError(f"descriptor arrays must be (N, D) alike: {desc_a.shape}, {desc_b.shape}")
    if desc_a.dtype != desc_b.dtype:
        raise ValueError(f"descriptor dtypes differ: {desc_a.dtype}, {desc_b.dtype}")
    if len(desc_a) == 0 or len(desc_b) < 2:
        return _empty()
    norm = cv2.NORM_HAMMING if desc_a.dtype == np.uint8 else cv2.NORM_L2
    if norm == cv2.NORM_L2:
        desc_a = desc_a.astype(np.float32, copy=False)
        desc_b = desc_b.astype(np.float32, copy=False)
    matcher = cv2.BFMatcher(norm)
    pairs = matcher.knnMatch(desc_a, desc_b, k=2)
    ia, ib, dist, rat = [], [], [], []
    for pair in pairs:
        if len(pair) < 2:
            continue
        best, second = pair
        r = (
            best.distance / second.distance
            if second.distance > 0
            else (0.0 if best.distance == 0 else 1.0)
        )
        if r < ratio:
            ia.append(best.queryIdx)
            ib.append(best.trainIdx)
            dist.append(best.distance)
            rat.append(r)
    if not ia:
        return _empty()
    idx_a, idx_b = np.array(ia, np.int64), np.array(ib, np.int64)
    distance, ratios = np.array(dist, np.float32), np.array(rat, np.float32)
    if mutual:
        back = matcher.match(desc_b, desc_a)
        nearest_of_b = np.full(len(desc_b), -1, np.int64)
        for m in back:
            nearest_of_b[m.queryIdx] = m.trainIdx
        keep = nearest_of_b[idx_b] == idx_a
        idx_a, idx_b, distance, ratios = idx_a[keep], idx_b[keep], distance[keep], ratios[keep]
    order = np.argsort(ratios, kind="stable")
    return Matches(idx_a[order], idx_b[order], distance[order], ratios[order])
