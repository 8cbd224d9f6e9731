"""numba kernels for brute-force nearest neighbours of float descriptors (L2).

The caller computes every dot product at once, ``g = a @ b.T`` in float32 (BLAS), so that
‖a_i − b_j‖² = ‖a_i‖² + ‖b_j‖² − 2·g_ij is known to within the rounding of ``g``. The
kernels find the nearest neighbours from that expansion and then recompute, in float64 and
in a fixed order, the exact distance of every candidate that the rounding could have put in
the wrong place (those within ``slack`` of the second best). The result is the exact
nearest and second-nearest neighbour whatever BLAS and CPU computed ``g``: the same on every
machine, as lockstep runs need. Every kernel releases the GIL and writes only its own rows.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _squared(a: np.ndarray, i: int, b: np.ndarray, j: int) -> float:
    """‖a_i − b_j‖² in float64, summed in index order."""
    total = 0.0
    for k in range(a.shape[1]):
        d = np.float64(a[i, k]) - np.float64(b[j, k])
        total += d * d
    return total


@njit(cache=True, nogil=True)
def nearest_two(
    g: np.ndarray,
    a: np.ndarray,
    b: np.ndarray,
    norm_b: np.ndarray,
    slack: np.ndarray,
    i0: int,
    i1: int,
    idx: np.ndarray,
    d1: np.ndarray,
    d2: np.ndarray,
) -> None:
    """For rows i0…i1 of ``a`` (Na, D) float32: the index of the nearest row of ``b`` (Nb ≥ 2,
    D) into ``idx`` (Na,) int64, and the nearest and second-nearest L2 distances into ``d1``
    and ``d2`` (Na,) float64. ``g`` (Na, Nb) float32 is a @ b.T, ``norm_b`` (Nb,) float64 the
    squared norms of b's rows, ``slack`` (Na,) float64 twice the bound on the error of
    2·g_ij in row i. Ties go to the lower index. From the other side (each row of b's nearest
    row of a): ``nearest_two(g.T, b, a, norm_a, …)``."""
    nb = b.shape[0]
    for i in range(i0, i1):
        best = np.inf
        second = np.inf
        for j in range(nb):
            v = norm_b[j] - 2.0 * np.float64(g[i, j])  # ‖a_i − b_j‖² − ‖a_i‖², rounded
            if v < second:
                if v < best:
                    second = best
                    best = v
                else:
                    second = v
        limit = second + slack[i]
        e1 = np.inf
        e2 = np.inf
        j1 = -1
        for j in range(nb):
            if norm_b[j] - 2.0 * np.float64(g[i, j]) <= limit:
                e = _squared(a, i, b, j)
                if e < e1:
                    e2 = e1
                    e1 = e
                    j1 = j
                elif e < e2:
                    e2 = e
        idx[i] = j1
        d1[i] = math.sqrt(e1)
        d2[i] = math.sqrt(e2)
