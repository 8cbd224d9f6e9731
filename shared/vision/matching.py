"""Descriptor matching with Lowe's ratio test, sorted best-first for PROSAC."""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class Correspondences:
    """Putative correspondences, best first (ascending ``ratio``): row i pairs
    ``desc_a[idx_a[i]]`` with ``desc_b[idx_b[i]]``; ``distance`` (N,) float32 descriptor
    distance; ``ratio`` (N,) float32 best / second-best distance."""

    idx_a: np.ndarray
    idx_b: np.ndarray
    distance: np.ndarray
    ratio: np.ndarray

    def __len__(self) -> int:
        return int(self.idx_a.shape[0])


def _empty() -> Correspondences:
    z = np.zeros(0, np.int64)
    return Correspondences(z, z.copy(), np.zeros(0, np.float32), np.zeros(0, np.float32))


def _nearest_two(
    desc_a: np.ndarray, desc_b: np.ndarray, norm: int
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For each row of ``desc_a``: index of its nearest row of ``desc_b`` (len ≥ 2), that
    distance and the second-nearest distance."""
    pairs = cv2.BFMatcher(norm).knnMatch(desc_a, desc_b, k=2)
    idx = np.full(len(desc_a), -1, np.int64)
    d1 = np.full(len(desc_a), np.inf, np.float32)
    d2 = np.full(len(desc_a), np.inf, np.float32)
    for pair in pairs:
        if len(pair) < 2:
            continue
        best, second = pair
        idx[best.queryIdx] = best.trainIdx
        d1[best.queryIdx] = best.distance
        d2[best.queryIdx] = second.distance
    return idx, d1, d2


def _nearest_one(desc_q: np.ndarray, desc_t: np.ndarray, norm: int) -> np.ndarray:
    out = np.full(len(desc_q), -1, np.int64)
    for m in cv2.BFMatcher(norm).match(desc_q, desc_t):
        out[m.queryIdx] = m.trainIdx
    return out


def _check_laplacian(lap: np.ndarray | None, n: int, name: str) -> np.ndarray | None:
    if lap is None:
        return None
    lap = np.asarray(lap)
    if lap.shape != (n,):
        raise ValueError(f"{name} must be ({n},) like its descriptors, got {lap.shape}")
    if not np.isin(lap, (-1, 1)).all():
        raise ValueError(f"{name} must hold only -1 and +1")
    return lap.astype(np.int8)


def match(
    desc_a: np.ndarray,
    desc_b: np.ndarray,
    *,
    ratio: float = 0.8,
    laplacian_a: np.ndarray | None = None,
    laplacian_b: np.ndarray | None = None,
    mutual: bool = False,
) -> Correspondences:
    """Match every row of ``desc_a`` (Na, D) to its nearest row of ``desc_b`` (Nb, D) and keep
    it when nearest / second-nearest distance < ``ratio`` (Lowe). Euclidean distance for
    float descriptors, Hamming for uint8 (binary) ones, by OpenCV's brute-force matcher.
    ``laplacian_a``/``laplacian_b`` (±1 per row, SURF's sign of the Laplacian): a row is only
    compared with rows of the same sign (Bay et al., §4.3) — both or neither. ``mutual``: also
    require a to be b's nearest neighbour (among rows of its sign). Sorted best-first by
    ratio; ties keep the order of ``desc_a``, so the result is deterministic."""
    if desc_a.ndim != 2 or desc_b.ndim != 2 or desc_a.shape[1] != desc_b.shape[1]:
        raise ValueError(f"descriptor arrays must be (N, D) alike: {desc_a.shape}, {desc_b.shape}")
    if desc_a.dtype != desc_b.dtype:
        raise ValueError(f"descriptor dtypes differ: {desc_a.dtype}, {desc_b.dtype}")
    if not 0 < ratio <= 1:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    if (laplacian_a is None) != (laplacian_b is None):
        raise ValueError("give both laplacian_a and laplacian_b, or neither")
    lap_a = _check_laplacian(laplacian_a, len(desc_a), "laplacian_a")
    lap_b = _check_laplacian(laplacian_b, len(desc_b), "laplacian_b")
    norm = cv2.NORM_HAMMING if desc_a.dtype == np.uint8 else cv2.NORM_L2
    if norm == cv2.NORM_L2:
        if not (np.isfinite(desc_a).all() and np.isfinite(desc_b).all()):
            raise ValueError("descriptors contain NaN or Inf")
        desc_a = desc_a.astype(np.float32, copy=False)
        desc_b = desc_b.astype(np.float32, copy=False)
    idx_b = np.full(len(desc_a), -1, np.int64)
    d1 = np.full(len(desc_a), np.inf, np.float32)
    d2 = np.full(len(desc_a), np.inf, np.float32)
    nearest_a_of_b = np.full(len(desc_b), -1, np.int64)
    groups = (
        [(np.arange(len(desc_a)), np.arange(len(desc_b)))]
        if lap_a is None or lap_b is None
        else [(np.flatnonzero(lap_a == s), np.flatnonzero(lap_b == s)) for s in (-1, 1)]
    )
    for rows_a, rows_b in groups:
        if len(rows_a) == 0 or len(rows_b) < 2:
            continue
        sub_a, sub_b = desc_a[rows_a], desc_b[rows_b]
        i, a1, a2 = _nearest_two(sub_a, sub_b, norm)
        found = i >= 0
        idx_b[rows_a[found]] = rows_b[i[found]]
        d1[rows_a], d2[rows_a] = a1, a2
        if mutual:
            back = _nearest_one(sub_b, sub_a, norm)
            ok = back >= 0
            nearest_a_of_b[rows_b[ok]] = rows_a[back[ok]]
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(d2 > 0, d1 / d2, np.where(d1 == 0, 0.0, 1.0)).astype(np.float32)
    keep = (idx_b >= 0) & (r < ratio)
    idx_a = np.flatnonzero(keep)
    if mutual:
        idx_a = idx_a[nearest_a_of_b[idx_b[idx_a]] == idx_a]
    if len(idx_a) == 0:
        return _empty()
    order = np.argsort(r[idx_a], kind="stable")
    idx_a = idx_a[order]
    return Correspondences(idx_a, idx_b[idx_a], d1[idx_a], r[idx_a])
