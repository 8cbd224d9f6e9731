"""Descriptor matching with Lowe's ratio test, sorted best-first for PROSAC."""

from __future__ import annotations

import functools
from dataclasses import dataclass

import cv2
import numpy as np
import threadpoolctl

from vservo.shared.vision import _matching_jit, parallel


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


# The rounding of a float32 dot product of D terms is at most D·u·‖a‖·‖b‖ (u = 2⁻²⁴;
# Higham, "Accuracy and Stability of Numerical Algorithms", 2002, §3.1); candidates are kept
# within twice that of the second best, with a factor 2 of margin.
_DOT_ROUNDING = 2.0**-24


# A thread's share of fewer dot products than this costs more to hand over than it saves:
# 500 points against 500 (125 000 products, in the two Laplacian groups) match in 1.41 ms
# on one thread and 1.53 on two after the loop's idle gap; 1000 against 1000 in 3.0 and 2.3.
MIN_SHARE_PRODUCTS = 250_000

Neighbours = tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray | None]


class _L2Block:
    """One group of rows to match: ``a`` (Na, D) against ``b`` (Nb ≥ 2, D) float32, with
    every dot product ``g`` (Na, Nb) float32 and the outputs: ``idx`` (Na,) int64 nearest row
    of b, ``d1``/``d2`` (Na,) float64 nearest and second-nearest L2 distances, ``back`` (Nb,)
    int64 each row of b's nearest row of a (exact: ``_matching_jit``)."""

    def __init__(self, a: np.ndarray, b: np.ndarray) -> None:
        self.a, self.b = a, b
        self.g = np.empty((len(a), len(b)), np.float32)
        a64, b64 = a.astype(np.float64), b.astype(np.float64)
        self.norm_a = np.einsum("ij,ij->i", a64, a64)
        self.norm_b = np.einsum("ij,ij->i", b64, b64)
        margin = 8.0 * a.shape[1] * _DOT_ROUNDING
        self.slack_a = margin * np.sqrt(self.norm_a) * np.sqrt(self.norm_b.max())
        self.slack_b = margin * np.sqrt(self.norm_b) * np.sqrt(self.norm_a.max())
        self.idx = np.full(len(a), -1, np.int64)
        self.d1, self.d2 = np.empty(len(a)), np.empty(len(a))
        self.back = np.full(len(b), -1, np.int64)
        self._spare = np.empty(len(b)), np.empty(len(b))  # b's distances to a: not needed

    def rows(self, i0: int, i1: int) -> None:
        np.matmul(self.a[i0:i1], self.b.T, out=self.g[i0:i1])
        _matching_jit.nearest_two(
            self.g, self.a, self.b, self.norm_b, self.slack_a, i0, i1, self.idx, self.d1, self.d2
        )

    def columns(self, j0: int, j1: int) -> None:
        _matching_jit.nearest_two(
            self.g.T, self.b, self.a, self.norm_a, self.slack_b, j0, j1, self.back, *self._spare
        )


def _l2_neighbours(
    pairs: list[tuple[np.ndarray, np.ndarray]], mutual: bool, threads: int
) -> list[Neighbours]:
    """For each (a, b) of ``pairs``: each row of a's nearest row of b, the nearest and
    second-nearest distances, and with ``mutual`` each row of b's nearest row of a (else
    None). The threads take bands of every pair's rows and compute their dot products with
    single-threaded BLAS calls: BLAS's own threads would spin on after it, against the
    detector's. No more threads than shares of ``MIN_SHARE_PRODUCTS``."""
    blocks = [_L2Block(a, b) for a, b in pairs]
    products = sum(len(a) * len(b) for a, b in pairs)
    threads = max(1, min(threads, products // MIN_SHARE_PRODUCTS))
    with _blas().limit(limits=1, user_api="blas"):
        parallel.in_shares([len(k.a) for k in blocks], threads, lambda i, *r: blocks[i].rows(*r))
        if mutual:
            parallel.in_shares(
                [len(k.b) for k in blocks], threads, lambda i, *r: blocks[i].columns(*r)
            )
    return [(k.idx, k.d1, k.d2, k.back if mutual else None) for k in blocks]


@functools.cache
def _blas() -> threadpoolctl.ThreadpoolController:
    return threadpoolctl.ThreadpoolController()


def _hamming_neighbours(
    pairs: list[tuple[np.ndarray, np.ndarray]], mutual: bool
) -> list[Neighbours]:
    """``_l2_neighbours`` for binary (uint8) descriptors, by OpenCV's brute-force matcher."""
    found: list[Neighbours] = []
    matcher = cv2.BFMatcher(cv2.NORM_HAMMING)
    for a, b in pairs:
        idx = np.full(len(a), -1, np.int64)
        d1, d2 = np.full(len(a), np.inf), np.full(len(a), np.inf)
        for best, second in matcher.knnMatch(a, b, k=2):
            idx[best.queryIdx] = best.trainIdx
            d1[best.queryIdx] = best.distance
            d2[best.queryIdx] = second.distance
        back = None
        if mutual:
            back = np.full(len(b), -1, np.int64)
            for m in matcher.match(b, a):
                back[m.queryIdx] = m.trainIdx
        found.append((idx, d1, d2, back))
    return found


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
    threads: int = 1,
) -> Correspondences:
    """Match every row of ``desc_a`` (Na, D) to its nearest row of ``desc_b`` (Nb, D) and keep
    it when nearest / second-nearest distance < ``ratio`` (Lowe). Euclidean distance for
    float descriptors (exact nearest neighbours, ``_l2_neighbours``, on ``threads`` threads),
    Hamming for uint8 (binary) ones (OpenCV's brute-force matcher).
    ``laplacian_a``/``laplacian_b`` (±1 per row, SURF's sign of the Laplacian): a row is only
    compared with rows of the same sign (Bay et al., §4.3) — both or neither. ``mutual``: also
    require a to be b's nearest neighbour (among rows of its sign). Sorted best-first by
    ratio; ties keep the order of ``desc_a``, so the result is deterministic. Distances tied
    for nearest (duplicate rows of ``desc_b``) give ratio 1: never kept."""
    if desc_a.ndim != 2 or desc_b.ndim != 2 or desc_a.shape[1] != desc_b.shape[1]:
        raise ValueError(f"descriptor arrays must be (N, D) alike: {desc_a.shape}, {desc_b.shape}")
    if desc_a.dtype != desc_b.dtype:
        raise ValueError(f"descriptor dtypes differ: {desc_a.dtype}, {desc_b.dtype}")
    if not 0 < ratio <= 1:
        raise ValueError(f"ratio must be in (0, 1], got {ratio}")
    if threads < 1:
        raise ValueError(f"threads must be ≥ 1, got {threads}")
    if (laplacian_a is None) != (laplacian_b is None):
        raise ValueError("give both laplacian_a and laplacian_b, or neither")
    lap_a = _check_laplacian(laplacian_a, len(desc_a), "laplacian_a")
    lap_b = _check_laplacian(laplacian_b, len(desc_b), "laplacian_b")
    binary = desc_a.dtype == np.uint8
    if not binary:
        if not (np.isfinite(desc_a).all() and np.isfinite(desc_b).all()):
            raise ValueError("descriptors contain NaN or Inf")
        desc_a = np.ascontiguousarray(desc_a, np.float32)
        desc_b = np.ascontiguousarray(desc_b, np.float32)
    idx_b = np.full(len(desc_a), -1, np.int64)
    d1 = np.full(len(desc_a), np.inf)
    d2 = np.full(len(desc_a), np.inf)
    nearest_a_of_b = np.full(len(desc_b), -1, np.int64)
    groups = (
        [(np.arange(len(desc_a)), np.arange(len(desc_b)))]
        if lap_a is None or lap_b is None
        else [(np.flatnonzero(lap_a == s), np.flatnonzero(lap_b == s)) for s in (-1, 1)]
    )
    live = [(ra, rb) for ra, rb in groups if len(ra) > 0 and len(rb) >= 2]
    pairs = [(desc_a[ra], desc_b[rb]) for ra, rb in live]
    found = _hamming_neighbours(pairs, mutual) if binary else _l2_neighbours(pairs, mutual, threads)
    for (rows_a, rows_b), (i, a1, a2, back) in zip(live, found, strict=True):
        idx_b[rows_a], d1[rows_a], d2[rows_a] = rows_b[i], a1, a2
        if back is not None:
            nearest_a_of_b[rows_b] = rows_a[back]
    # Two rows of b at distance 0 (duplicates) are as ambiguous as any two at one distance.
    with np.errstate(divide="ignore", invalid="ignore"):
        r = np.where(d2 > 0, d1 / d2, 1.0).astype(np.float32)
    keep = (idx_b >= 0) & (r < ratio)
    idx_a = np.flatnonzero(keep)
    if mutual:
        idx_a = idx_a[nearest_a_of_b[idx_b[idx_a]] == idx_a]
    if len(idx_a) == 0:
        return _empty()
    order = np.argsort(r[idx_a], kind="stable")
    idx_a = idx_a[order]
    return Correspondences(idx_a, idx_b[idx_a], d1[idx_a].astype(np.float32), r[idx_a])


def warm_up() -> None:
    """Load (or compile and cache) the matching kernels now, not on the first frame."""
    rng = np.random.default_rng(0)
    a = rng.standard_normal((4, 8)).astype(np.float32)
    match(a, a[::-1].copy(), mutual=True)
