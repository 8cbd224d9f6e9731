"""numba kernels for SURF's hot loops (Bay et al., §3–4): the integral image, the box-filter
Hessian maps (rows vectorised: each box corner's samples are one view of an integral-image
row), their 3×3×3 maxima (a vectorised in-row test first), the sub-sample refinement, the
orientation and the descriptor per point.

Each has a numpy counterpart of the same signature in ``_surf_numpy``, computing the same
values in the same order of operations (the integral image, the Hessian maps, the maxima and
the refinement agree bit for bit), so that ``tests/test_surf.py`` holds the two to each
other. Every kernel releases the GIL, so that ``SurfParams.threads`` can run disjoint shares
of one on threads. Compiled once and cached on disk (``cache=True``); call
``surf.warm_up()`` at process start so that no frame pays for loading or compiling.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

# The orientation and the descriptor fuse multiply-adds (LLVM's ``contract``; no
# reassociation, so every sum keeps its order: the numpy reference agrees to 1e-15; the gain
# is in docs/benchmarks.md). Every function they call carries the flag too: numba compiles a
# callee with its caller's flags added to its own, so a callee without it would round one way
# or the other depending on which caller compiled it first.
CONTRACT = {"contract"}


@njit(cache=True, nogil=True)
def integral(img: np.ndarray, scale: float, pad: int, out: np.ndarray, phases: np.ndarray) -> None:
    """The integral image of ``img`` / ``scale`` (``img`` (h, w) uint8 or float64, each
    pixel divided as it is read) into ``out`` (h + 1 + 2·pad, w + 1 + 2·pad) float64:
    out[pad + y, pad + x] = Σ img[r < y, c < x] / scale (Bay et al., §3.1), padded as
    ``np.pad(…, mode="edge")`` pads, summed in the order of ``cumsum(0).cumsum(1)``. Each row
    is also split into ``phases`` (step, rows, ⌈cols / step⌉) as it is made (``_split``),
    unless that has no rows."""
    h, w = img.shape
    col = np.zeros(w)
    split = phases.shape[1] > 0
    for r in range(pad + 1):
        out[r, :] = 0.0
        if split:
            _split(out[r], phases, r)
    for y in range(h):
        row = out[pad + 1 + y]
        row[: pad + 1] = 0.0
        run = 0.0
        for x in range(w):
            col[x] += img[y, x] / scale
            run += col[x]
            row[pad + 1 + x] = run
        row[pad + 1 + w :] = run
        if split:
            _split(row, phases, pad + 1 + y)
    last = out[pad + h]
    for r in range(pad + h + 1, out.shape[0]):
        out[r, :] = last
        if split:
            _split(last, phases, r)


@njit(cache=True, nogil=True)
def _split(row: np.ndarray, phases: np.ndarray, r: int) -> None:
    """phases[p, r, j] = row[j·step + p] (step = phases.shape[0]): at that step, the samples
    of a box corner are one contiguous run of a phase's row. A phase's columns past the row
    are left as they are."""
    step = phases.shape[0]
    w = row.shape[0]
    for p in range(step):
        o = phases[p, r]
        for j in range((w - p + step - 1) // step):
            o[j] = row[j * step + p]


@njit(cache=True, nogil=True)
def _hessian_views(
    side: int,
    weight: float,
    drow: np.ndarray,
    srow: np.ndarray,
    ya0: np.ndarray,
    ya1: np.ndarray,
    yb0: np.ndarray,
    yb1: np.ndarray,
    yc0: np.ndarray,
    yc1: np.ndarray,
    yd0: np.ndarray,
    yd1: np.ndarray,
    xa0: np.ndarray,
    xa1: np.ndarray,
    xb0: np.ndarray,
    xb1: np.ndarray,
    xm0: np.ndarray,
    xm1: np.ndarray,
    xn0: np.ndarray,
    xn1: np.ndarray,
    g_l: np.ndarray,
    g_c: np.ndarray,
    g_1: np.ndarray,
    g_p: np.ndarray,
    h_l: np.ndarray,
    h_c: np.ndarray,
    h_1: np.ndarray,
    h_p: np.ndarray,
    i_l: np.ndarray,
    i_c: np.ndarray,
    i_1: np.ndarray,
    i_p: np.ndarray,
    j_l: np.ndarray,
    j_c: np.ndarray,
    j_1: np.ndarray,
    j_p: np.ndarray,
) -> None:
    """det(H) and the Laplacian's sign of one row from the integral image at each box
    corner, one view per corner (x0/x1: the box's left/right column; a/b: its top/bottom
    row; see ``_hessian_row``). Each box sum is ii[r1, c1] − ii[r0, c1] − ii[r1, c0] +
    ii[r0, c0], in the numpy reference's order of operations, so that the maps agree with it bit
    for bit."""
    area = float(side * side)
    for ix in range(drow.shape[0]):
        dyy = (yb1[ix] - ya1[ix] - yb0[ix] + ya0[ix]) - 3 * (yd1[ix] - yc1[ix] - yd0[ix] + yc0[ix])
        dxx = (xb1[ix] - xa1[ix] - xb0[ix] + xa0[ix]) - 3 * (xn1[ix] - xm1[ix] - xn0[ix] + xm0[ix])
        dxy = (
            (h_c[ix] - g_c[ix] - h_l[ix] + g_l[ix])
            + (j_p[ix] - i_p[ix] - j_1[ix] + i_1[ix])
            - (h_p[ix] - g_p[ix] - h_1[ix] + g_1[ix])
            - (j_c[ix] - i_c[ix] - j_l[ix] + i_l[ix])
        )
        dxx /= area
        dyy /= area
        dxy /= area
        w = weight * dxy
        drow[ix] = dxx * dyy - w * w
        srow[ix] = 1 if dxx + dyy >= 0 else -1


@njit(cache=True, nogil=True)
def _hessian_row(
    ii: np.ndarray,
    r: int,
    pad: int,
    side: int,
    step: int,
    weight: float,
    drow: np.ndarray,
    srow: np.ndarray,
) -> None:
    """One row of ``hessian_octave`` at a sampling step without a phased copy (4 and more:
    small maps, for which the copy costs what it saves): as ``_hessian_phased_row``, through
    strided views."""
    n = step * drow.shape[0]
    lobe = side // 3
    half = (side - 1) // 2
    mid = (lobe - 1) // 2
    c = pad
    ya, yb, yc, yd = ii[r - half], ii[r + half + 1], ii[r - mid], ii[r + mid + 1]
    q0, q1 = c - (lobe - 1), c + lobe
    xa, xb = ii[r - (lobe - 1)], ii[r + lobe]
    e0, e1, m0, m1 = c - half, c + half + 1, c - mid, c + mid + 1
    g, h, i, j = ii[r - lobe], ii[r], ii[r + 1], ii[r + lobe + 1]
    cl, c1, cp = c - lobe, c + 1, c + lobe + 1
    k = step
    _hessian_views(
        side,
        weight,
        drow,
        srow,
        ya[q0 : q0 + n : k],
        ya[q1 : q1 + n : k],
        yb[q0 : q0 + n : k],
        yb[q1 : q1 + n : k],
        yc[q0 : q0 + n : k],
        yc[q1 : q1 + n : k],
        yd[q0 : q0 + n : k],
        yd[q1 : q1 + n : k],
        xa[e0 : e0 + n : k],
        xa[e1 : e1 + n : k],
        xb[e0 : e0 + n : k],
        xb[e1 : e1 + n : k],
        xa[m0 : m0 + n : k],
        xa[m1 : m1 + n : k],
        xb[m0 : m0 + n : k],
        xb[m1 : m1 + n : k],
        g[cl : cl + n : k],
        g[c : c + n : k],
        g[c1 : c1 + n : k],
        g[cp : cp + n : k],
        h[cl : cl + n : k],
        h[c : c + n : k],
        h[c1 : c1 + n : k],
        h[cp : cp + n : k],
        i[cl : cl + n : k],
        i[c : c + n : k],
        i[c1 : c1 + n : k],
        i[cp : cp + n : k],
        j[cl : cl + n : k],
        j[c : c + n : k],
        j[c1 : c1 + n : k],
        j[cp : cp + n : k],
    )


@njit(cache=True, nogil=True)
def _run(phased: np.ndarray, r: int, c: int, n: int) -> np.ndarray:
    """ii[r, c], ii[r, c + step], … (n samples) as one contiguous view of ``phased``."""
    step = phased.shape[0]
    return phased[c % step, r, c // step : c // step + n]


@njit(cache=True, nogil=True)
def _hessian_phased_row(
    phased: np.ndarray,
    r: int,
    pad: int,
    side: int,
    weight: float,
    drow: np.ndarray,
    srow: np.ndarray,
) -> None:
    """One row of ``hessian_octave`` from ``phased`` (the integral image as its step's column
    phases, made by ``integral``; at step 1 the image itself): each box corner's samples are one
    contiguous view, so that the loop over them vectorises. Dyy: rows ±half (outer box) and
    ±mid (middle lobe), columns of the lobe's width; Dxx the transpose; Dxy: four lobes
    around the centre's one-pixel cross, rows and columns −lobe, 0, 1, lobe + 1."""
    n = drow.shape[0]
    lobe = side // 3
    half = (side - 1) // 2
    mid = (lobe - 1) // 2
    c = pad
    ya, yb, yc, yd = r - half, r + half + 1, r - mid, r + mid + 1
    q0, q1 = c - (lobe - 1), c + lobe
    xa, xb = r - (lobe - 1), r + lobe
    e0, e1, m0, m1 = c - half, c + half + 1, c - mid, c + mid + 1
    g, h, i, j = r - lobe, r, r + 1, r + lobe + 1
    cl, c1, cp = c - lobe, c + 1, c + lobe + 1
    v = phased
    _hessian_views(
        side,
        weight,
        drow,
        srow,
        _run(v, ya, q0, n),
        _run(v, ya, q1, n),
        _run(v, yb, q0, n),
        _run(v, yb, q1, n),
        _run(v, yc, q0, n),
        _run(v, yc, q1, n),
        _run(v, yd, q0, n),
        _run(v, yd, q1, n),
        _run(v, xa, e0, n),
        _run(v, xa, e1, n),
        _run(v, xb, e0, n),
        _run(v, xb, e1, n),
        _run(v, xa, m0, n),
        _run(v, xa, m1, n),
        _run(v, xb, m0, n),
        _run(v, xb, m1, n),
        _run(v, g, cl, n),
        _run(v, g, c, n),
        _run(v, g, c1, n),
        _run(v, g, cp, n),
        _run(v, h, cl, n),
        _run(v, h, c, n),
        _run(v, h, c1, n),
        _run(v, h, cp, n),
        _run(v, i, cl, n),
        _run(v, i, c, n),
        _run(v, i, c1, n),
        _run(v, i, cp, n),
        _run(v, j, cl, n),
        _run(v, j, c, n),
        _run(v, j, c1, n),
        _run(v, j, cp, n),
    )


@njit(cache=True, nogil=True)
def hessian_octave(
    ii: np.ndarray,
    phased: np.ndarray,
    pad: int,
    sides: np.ndarray,
    step: int,
    weight: float,
    det: np.ndarray,
    sign: np.ndarray,
    k0: int,
    k1: int,
    y0: int,
    y1: int,
) -> None:
    """Rows ``y0``…``y1 - 1`` of layers ``k0``…``k1 - 1`` of one octave: det(H) into ``det``
    (layers, ny, nx) float64 and the sign of the Laplacian into ``sign`` (layers, ny, nx)
    int8, for the box filters of sides ``sides`` (layers,) sampled every ``step`` pixels
    (Bay et al., §3.2–3.4), bit for bit as the numpy reference computes them. ``phased``: the
    integral image ``ii`` as ``step`` column phases (see ``integral``) when it has ``step``
    of them, read contiguously (a box corner's samples are then one run of a phase's row, a
    loop that vectorises); otherwise ``ii`` is read through strided views. The detector
    computes the inner layers; ``det_at`` gives the rest where they are read."""
    for k in range(k0, k1):
        for iy in range(y0, y1):
            r = pad + iy * step
            if phased.shape[0] == step:
                _hessian_phased_row(phased, r, pad, sides[k], weight, det[k, iy], sign[k, iy])
            else:
                _hessian_row(ii, r, pad, sides[k], step, weight, det[k, iy], sign[k, iy])


@njit(cache=True, nogil=True, inline="always")
def det_at(
    ii: np.ndarray, pad: int, side: int, step: int, weight: float, iy: int, ix: int
) -> float:
    """det(H) of the box filter of side ``side`` at one sample (iy, ix) of the grid of step
    ``step``: ``_hessian_views``'s arithmetic for one element, in its order, so the value is
    the map's bit for bit."""
    lobe = side // 3
    half = (side - 1) // 2
    mid = (lobe - 1) // 2
    r = pad + iy * step
    c = pad + ix * step
    q0, q1 = c - (lobe - 1), c + lobe
    dyy = (
        ii[r + half + 1, q1] - ii[r - half, q1] - ii[r + half + 1, q0] + ii[r - half, q0]
    ) - 3 * (ii[r + mid + 1, q1] - ii[r - mid, q1] - ii[r + mid + 1, q0] + ii[r - mid, q0])
    ra, rb = r - (lobe - 1), r + lobe
    e0, e1, m0, m1 = c - half, c + half + 1, c - mid, c + mid + 1
    dxx = (ii[rb, e1] - ii[ra, e1] - ii[rb, e0] + ii[ra, e0]) - 3 * (
        ii[rb, m1] - ii[ra, m1] - ii[rb, m0] + ii[ra, m0]
    )
    g, h, i, j = r - lobe, r, r + 1, r + lobe + 1
    cl, c1, cp = c - lobe, c + 1, c + lobe + 1
    dxy = (
        (ii[h, c] - ii[g, c] - ii[h, cl] + ii[g, cl])
        + (ii[j, cp] - ii[i, cp] - ii[j, c1] + ii[i, c1])
        - (ii[h, cp] - ii[g, cp] - ii[h, c1] + ii[g, c1])
        - (ii[j, c] - ii[i, c] - ii[j, cl] + ii[i, cl])
    )
    area = float(side * side)
    dxx /= area
    dyy /= area
    dxy /= area
    w = weight * dxy
    return dxx * dyy - w * w


@njit(cache=True, nogil=True)
def _value(
    stack: np.ndarray,
    ii: np.ndarray,
    pad: int,
    sides: np.ndarray,
    step: int,
    weight: float,
    k: int,
    y: int,
    x: int,
) -> float:
    """stack[k, y, x], computed by ``det_at`` in the outer layers (0 and the last), which
    the detector does not map: only their samples next to a candidate are ever read."""
    if k == 0 or k == stack.shape[0] - 1:
        return det_at(ii, pad, sides[k], step, weight, y, x)
    return stack[k, y, x]


@njit(cache=True, nogil=True)
def _row_peaks(row: np.ndarray, threshold: float, flag: np.ndarray) -> None:
    """flag[x] = 1 where row[x] is above ``threshold`` and ≥ its two neighbours in the row
    (one outside the row counts as −∞): the cheap first test of ``local_maxima``, a loop
    that vectorises."""
    nx = row.shape[0]
    a, b, c, f = row[: nx - 2], row[1 : nx - 1], row[2:], flag[1 : nx - 1]
    for x in range(nx - 2):
        f[x] = (b[x] > threshold) & (b[x] >= a[x]) & (b[x] >= c[x])
    flag[0] = (row[0] > threshold) & (row[0] >= row[1])
    flag[nx - 1] = (row[nx - 1] > threshold) & (row[nx - 1] >= row[nx - 2])


# The 3×3 block around a sample, its centre first: where the maps are smooth the sample
# across from it in the next layer is the likeliest to exceed it, and an outer layer's
# sample costs a det_at.
_AROUND_Y = np.array([0, 0, 0, -1, 1, -1, -1, 1, 1])
_AROUND_X = np.array([0, -1, 1, 0, 0, -1, 1, -1, 1])


@njit(cache=True, nogil=True)
def local_maxima(
    stack: np.ndarray,
    ii: np.ndarray,
    pad: int,
    sides: np.ndarray,
    step: int,
    weight: float,
    threshold: float,
    y0: int,
    y1: int,
) -> np.ndarray:
    """(k, y, x) rows (M, 3) int64 of inner-layer samples of rows ``y0``…``y1 - 1`` above
    ``threshold`` and ≥ all 26 neighbours in their 3×3×3 block (outside the map counts as
    −∞), in C order (Bay et al., §3.2–3.4). The outer layers of ``stack`` are not read:
    their samples come from ``det_at`` (``ii``, ``pad``, the octave's ``sides``, ``step``,
    ``weight``), for the few that pass the tests in the sample's own layer and the inner
    one beside it."""
    n, ny, nx = stack.shape
    out = np.empty((1024, 3), np.int64)
    m = 0
    if nx < 2:
        return out[:0].copy()
    flag = np.zeros(nx, np.bool_)
    for k in range(1, n - 1):
        inner = 1 if k + 1 < n - 1 else -1  # the neighbouring layer that is mapped, if any
        for y in range(y0, y1):
            _row_peaks(stack[k, y], threshold, flag)
            for x in range(nx):
                if not flag[x]:
                    continue
                v = stack[k, y, x]
                ok = True
                for t in range(9):  # its own layer
                    yy, xx = y + _AROUND_Y[t], x + _AROUND_X[t]
                    if 0 <= yy < ny and 0 <= xx < nx and stack[k, yy, xx] > v:
                        ok = False
                        break
                for dk in (inner, -inner):  # the layers beside it, a mapped one first
                    if not ok:
                        break
                    for t in range(9):
                        yy, xx = y + _AROUND_Y[t], x + _AROUND_X[t]
                        if 0 <= yy < ny and 0 <= xx < nx:
                            if _value(stack, ii, pad, sides, step, weight, k + dk, yy, xx) > v:
                                ok = False
                                break
                if ok:
                    if m == out.shape[0]:
                        grown = np.empty((2 * m, 3), np.int64)
                        grown[:m] = out
                        out = grown
                    out[m, 0] = k
                    out[m, 1] = y
                    out[m, 2] = x
                    m += 1
    return out[:m].copy()


@njit(cache=True, nogil=True)
def _fit(
    stack: np.ndarray,
    ii: np.ndarray,
    pad: int,
    sides: np.ndarray,
    step: int,
    weight: float,
    k: int,
    y: int,
    x: int,
) -> tuple[float, float, float, float, bool]:
    """One Newton step of the 3-D quadratic fit at interior sample (k, y, x): the offset
    (dk, dy, dx) in samples, the interpolated response, and whether H was solvable. H is
    solved by Cramer's rule, in the order of operations of ``_surf_numpy._fit``. The
    layers k ± 1 are read through ``_value`` (an outer one is not mapped)."""

    def at(dk: int, dy: int, dx: int) -> float:
        return _value(stack, ii, pad, sides, step, weight, k + dk, y + dy, x + dx)

    c = stack[k, y, x]
    g0 = 0.5 * (at(1, 0, 0) - at(-1, 0, 0))
    g1 = 0.5 * (stack[k, y + 1, x] - stack[k, y - 1, x])
    g2 = 0.5 * (stack[k, y, x + 1] - stack[k, y, x - 1])
    h00 = at(1, 0, 0) + at(-1, 0, 0) - 2 * c
    h11 = stack[k, y + 1, x] + stack[k, y - 1, x] - 2 * c
    h22 = stack[k, y, x + 1] + stack[k, y, x - 1] - 2 * c
    h01 = 0.25 * (at(1, 1, 0) - at(1, -1, 0) - at(-1, 1, 0) + at(-1, -1, 0))
    h02 = 0.25 * (at(1, 0, 1) - at(1, 0, -1) - at(-1, 0, 1) + at(-1, 0, -1))
    h12 = 0.25 * (
        stack[k, y + 1, x + 1]
        - stack[k, y + 1, x - 1]
        - stack[k, y - 1, x + 1]
        + stack[k, y - 1, x - 1]
    )
    a00 = h11 * h22 - h12 * h12
    a01 = h02 * h12 - h01 * h22
    a02 = h01 * h12 - h02 * h11
    det = h00 * a00 + h01 * a01 + h02 * a02
    if not abs(det) > 1e-30:
        return 0.0, 0.0, 0.0, c, False
    a11 = h00 * h22 - h02 * h02
    a12 = h01 * h02 - h00 * h12
    a22 = h00 * h11 - h01 * h01
    o0 = -(a00 * g0 + a01 * g1 + a02 * g2) / det
    o1 = -(a01 * g0 + a11 * g1 + a12 * g2) / det
    o2 = -(a02 * g0 + a12 * g1 + a22 * g2) / det
    return o0, o1, o2, c + 0.5 * (g0 * o0 + g1 * o1 + g2 * o2), True


@njit(cache=True, nogil=True)
def _toward(offset: float) -> int:
    """The step (−1, 0 or 1 sample) toward a peak ``offset`` samples away."""
    if offset > 0.5:
        return 1
    if offset < -0.5:
        return -1
    return 0


@njit(cache=True, nogil=True)
def refine(
    stack: np.ndarray,
    ii: np.ndarray,
    pad: int,
    sides: np.ndarray,
    step: int,
    weight: float,
    cand: np.ndarray,
    iterations: int,
) -> tuple[np.ndarray, np.ndarray]:
    """``_surf_numpy.refine`` (Bay et al., §3.2–3.4) per candidate: fit; where an
    offset exceeds 0.5 sample, move one sample toward the peak and fit again, at most
    ``iterations`` fits. Returns (k, y, x, dk, dy, dx) rows (N, 6) and responses (N,), one per
    distinct final sample (its first fit in the numpy reference's order), sorted by (k, y, x)."""
    n, ny, nx = stack.shape
    m = cand.shape[0]
    rows = np.empty((m, 6))
    values = np.empty(m)
    when = np.empty(m, np.int64)  # the iteration of each row's fit, then its candidate
    found = 0
    for i in range(m):
        k, y, x = cand[i, 0], cand[i, 1], cand[i, 2]
        for it in range(iterations):
            if not (1 <= k <= n - 2 and 0 < y < ny - 1 and 0 < x < nx - 1):
                break
            o0, o1, o2, value, ok = _fit(stack, ii, pad, sides, step, weight, k, y, x)
            if not ok:
                break
            if abs(o0) <= 0.5 and abs(o1) <= 0.5 and abs(o2) <= 0.5:
                rows[found, 0], rows[found, 1], rows[found, 2] = k, y, x
                rows[found, 3], rows[found, 4], rows[found, 5] = o0, o1, o2
                values[found] = value
                when[found] = it * m + i
                found += 1
                break
            k += _toward(o0)
            y += _toward(o1)
            x += _toward(o2)
    key = np.empty(found, np.int64)
    for f in range(found):
        key[f] = ((int(rows[f, 0]) * ny + int(rows[f, 1])) * nx + int(rows[f, 2])) * (
            iterations * m
        ) + when[f]
    order = np.argsort(key)
    keep = np.empty(found, np.int64)
    kept = 0
    last = -1
    for f in order:
        sample = key[f] // (iterations * m)
        if sample != last:
            keep[kept] = f
            kept += 1
            last = sample
    return rows[keep[:kept]].copy(), values[keep[:kept]].copy()


@njit(cache=True, nogil=True, fastmath=CONTRACT)
def _coord(v: float, pad: int, n: int) -> tuple[int, float]:
    """Cell index and fraction of image coordinate ``v`` on a padded integral-image axis of
    length ``n``: pixels are unit squares centred on integer coordinates, so the integral
    image's index of v is v + 0.5 (+ pad); clamped to the array (zeros beyond the image)."""
    r = min(max(v + 0.5 + pad, 0.0), n - 1.0)
    r0 = min(int(r), n - 2)
    return r0, r - r0


@njit(cache=True, nogil=True, fastmath=CONTRACT)
def _at(ii: np.ndarray, r0: int, a: float, c0: int, b: float) -> float:
    """Bilinear interpolation of the integral image: Σ I over the continuous region
    above-left of the point, exact for a piecewise-constant image (Bay et al., §3.1)."""
    top = ii[r0, c0] + b * (ii[r0, c0 + 1] - ii[r0, c0])
    bottom = ii[r0 + 1, c0] + b * (ii[r0 + 1, c0 + 1] - ii[r0 + 1, c0])
    return top + a * (bottom - top)


# atan t on [0, 1] ≈ π/4·t − t·(t − 1)·(ATAN_A + ATAN_B·t), within 0.0015 rad (Rajan, Wang,
# Inkol & Joyal, "Efficient approximations for the arctangent function", IEEE Signal
# Processing Magazine 2006): the orientation's bins are 0.15 rad wide.
ATAN_A, ATAN_B = 0.2447, 0.0663


@njit(cache=True, nogil=True, fastmath=CONTRACT)
def direction(dx: float, dy: float) -> float:
    """The direction of (dx, dy) in [0, 2π), atan2's within 0.0015 rad: octant symmetry
    around ``ATAN_A``/``ATAN_B``'s approximation, written as selects rather than branches,
    one division; ``_surf_numpy.direction`` is the same arithmetic on arrays. (0, 0) gives 0."""
    ax, ay = abs(dx), abs(dy)
    swap = ay > ax
    big = ay if swap else ax
    t = (ax if swap else ay) / (big if big > 0.0 else 1.0)
    a = math.pi / 4 * t - t * (t - 1.0) * (ATAN_A + ATAN_B * t)
    a = math.pi / 2 - a if swap else a
    a = math.pi - a if dx < 0 else a
    a = 2 * math.pi - a if dy < 0 else a
    return a if big > 0.0 else 0.0


@njit(cache=True, nogil=True, fastmath=CONTRACT)
def _haar_lattice(lattice: np.ndarray, r: int, c: int, h: int) -> tuple[float, float]:
    """Haar responses (dx, dy: right minus left half, bottom minus top half) of the box
    centred at lattice point (r, c) with corners ``h`` lattice steps away, from the integral
    image's values on the lattice (rows, cols)."""
    a_tl, a_tc, a_tr = lattice[r - h, c - h], lattice[r - h, c], lattice[r - h, c + h]
    a_ml, a_mr = lattice[r, c - h], lattice[r, c + h]
    a_bl, a_bc, a_br = lattice[r + h, c - h], lattice[r + h, c], lattice[r + h, c + h]
    right_half = a_br - a_tr - a_bc + a_tc
    left_half = a_bc - a_tc - a_bl + a_tl
    bottom_half = a_br - a_mr - a_bl + a_ml
    top_half = a_mr - a_tr - a_ml + a_tl
    return right_half - left_half, bottom_half - top_half


@njit(cache=True, nogil=True, fastmath=CONTRACT)
def orientation(
    ii: np.ndarray,
    pad: int,
    xy: np.ndarray,
    scale: np.ndarray,
    orient_i: np.ndarray,
    orient_j: np.ndarray,
    orient_w: np.ndarray,
    n_bins: int,
    bins_per_window: int,
    angle: np.ndarray,
) -> None:
    """The dominant orientation (Bay et al., §4.1) of points ``xy`` (N, 2), ``scale`` (N,)
    into ``angle`` (N,) float32: Haar responses of side 4s at the samples (``orient_i``,
    ``orient_j``) in units of s, weighted by ``orient_w``, binned by ``direction`` into
    ``n_bins`` bins; the angle of the longest sum over a window of ``bins_per_window`` bins.
    The sample layout, weights and bins come from the caller, so that the numpy reference
    (``_surf_numpy.orientation``) sums the same samples in the same order."""
    n = xy.shape[0]
    m = orient_i.shape[0]
    # The angle bins, extended by the window's length − 1 with their first entries, so that
    # a window that wraps around reads on without a modulo.
    bin_x = np.empty(n_bins + bins_per_window - 1)
    bin_y = np.empty(n_bins + bins_per_window - 1)
    two_pi = 2 * math.pi
    # The Haar boxes (side 4s around samples on a grid of spacing s) have their corners on
    # the lattice p + (m, n)·s, |m|, |n| ≤ reach: each lattice value once per point.
    reach = int(np.max(np.abs(orient_i))) + 2
    hp, wp = ii.shape
    lattice = np.empty((2 * reach + 1, 2 * reach + 1))
    needed = np.zeros((2 * reach + 1, 2 * reach + 1), np.bool_)
    sample_r = np.empty(m, np.int64)
    sample_c = np.empty(m, np.int64)
    sample_x, sample_y, sample_bin = np.empty(m), np.empty(m), np.empty(m, np.int64)
    for q in range(m):
        sample_r[q], sample_c[q] = int(orient_j[q]) + reach, int(orient_i[q]) + reach
        for dr in (-2, 0, 2):
            for dc in (-2, 0, 2):
                needed[sample_r[q] + dr, sample_c[q] + dc] = True
    need_u, need_v = np.nonzero(needed)  # the lattice points read, row-major
    lat_r, lat_a = np.empty(2 * reach + 1, np.int64), np.empty(2 * reach + 1)
    lat_c, lat_b = np.empty(2 * reach + 1, np.int64), np.empty(2 * reach + 1)
    for p in range(n):
        px = np.float64(xy[p, 0])
        py = np.float64(xy[p, 1])
        s = np.float64(scale[p])
        for d in range(2 * reach + 1):
            lat_r[d], lat_a[d] = _coord(py + (d - reach) * s, pad, hp)
            lat_c[d], lat_b[d] = _coord(px + (d - reach) * s, pad, wp)
        for e in range(need_u.shape[0]):
            u, v = need_u[e], need_v[e]
            lattice[u, v] = _at(ii, lat_r[u], lat_a[u], lat_c[v], lat_b[v])
        # Responses and their bins first, then the sums: one loop doing both waits on each
        # response's direction before its bin can be read.
        for q in range(m):
            dx, dy = _haar_lattice(lattice, sample_r[q], sample_c[q], 2)
            sample_x[q] = dx * orient_w[q]
            sample_y[q] = dy * orient_w[q]
            sample_bin[q] = min(
                int(direction(sample_x[q], sample_y[q]) / two_pi * n_bins), n_bins - 1
            )
        bin_x[:] = 0.0
        bin_y[:] = 0.0
        for q in range(m):
            if sample_x[q] != 0.0 or sample_y[q] != 0.0:
                bin_x[sample_bin[q]] += sample_x[q]
                bin_y[sample_bin[q]] += sample_y[q]
        best = -1.0
        bx = 0.0
        by = 0.0
        for k in range(bins_per_window - 1):
            bin_x[n_bins + k] = bin_x[k]
            bin_y[n_bins + k] = bin_y[k]
        for k in range(n_bins):
            sx = bin_x[k]
            sy = bin_y[k]
            for d in range(1, bins_per_window):
                sx += bin_x[k + d]
                sy += bin_y[k + d]
            norm2 = sx * sx + sy * sy
            if norm2 > best:
                best = norm2
                bx = sx
                by = sy
        angle[p] = math.atan2(by, bx)


@njit(cache=True, nogil=True, fastmath=CONTRACT)
def descriptors(
    ii: np.ndarray,
    pad: int,
    xy: np.ndarray,
    scale: np.ndarray,
    angle: np.ndarray,
    extended: bool,
    desc_w: np.ndarray,
    out: np.ndarray,
) -> None:
    """The unit descriptor (Bay et al., §4.2) of points ``xy`` (N, 2), ``scale`` (N,),
    ``angle`` (N,) float32 into ``out`` (N, 64 or 128) float32: the window of side × side cells
    of s (side² = len(``desc_w``)) rotated by the angle, a lattice of box sums of side s at the
    exact rotated positions, each cell's Haar responses the differences of its 2×2 corners,
    weighted by ``desc_w``, summed per 4×4 sub-square (``side // 4`` cells square,
    row-major) as the numpy reference (``_surf_numpy.descriptors``) sums them."""
    n = xy.shape[0]
    width = out.shape[1]
    per_cell = width // 16
    acc = np.empty(width)
    side = int(round(math.sqrt(desc_w.shape[0])))
    per = side // 4
    patch = np.empty((side + 1, side + 1))
    hp, wp = ii.shape
    for p in range(n):
        px = np.float64(xy[p, 0])
        py = np.float64(xy[p, 1])
        s = np.float64(scale[p])
        co = math.cos(np.float64(angle[p]))
        sn = math.sin(np.float64(angle[p]))
        # The window as a lattice of box sums of side s at the rotated positions (u, v) =
        # (b − side/2, a − side/2)·s.
        half = 0.5 * s
        for a in range(side + 1):
            vv = a - side / 2
            for b in range(side + 1):
                uu = b - side / 2
                cx = px + s * (uu * co - vv * sn)
                cy = py + s * (uu * sn + vv * co)
                r0, a0 = _coord(cy - half, pad, hp)
                r1, a1 = _coord(cy + half, pad, hp)
                c0, b0 = _coord(cx - half, pad, wp)
                c1, b1 = _coord(cx + half, pad, wp)
                patch[a, b] = (
                    _at(ii, r1, a1, c1, b1)
                    - _at(ii, r0, a0, c1, b1)
                    - _at(ii, r1, a1, c0, b0)
                    + _at(ii, r0, a0, c0, b0)
                )
        # Each cell summed in registers, its samples in the order a row-major pass over all
        # of them adds them: the same sums, without a store and reload per sample.
        for cell in range(16):
            v0, u0 = (cell // 4) * per, (cell % 4) * per
            s0 = s1 = s2 = s3 = s4 = s5 = s6 = s7 = 0.0
            for iv in range(v0, v0 + per):
                for iu in range(u0, u0 + per):
                    q = iv * side + iu
                    tl, tr = patch[iv, iu], patch[iv, iu + 1]
                    bl, br = patch[iv + 1, iu], patch[iv + 1, iu + 1]
                    rx = (tr + br - tl - bl) * desc_w[q]
                    ry = (bl + br - tl - tr) * desc_w[q]
                    if extended:
                        if ry >= 0:
                            s0 += rx
                            s2 += abs(rx)
                        else:
                            s1 += rx
                            s3 += abs(rx)
                        if rx >= 0:
                            s4 += ry
                            s6 += abs(ry)
                        else:
                            s5 += ry
                            s7 += abs(ry)
                    else:
                        s0 += rx
                        s1 += ry
                        s2 += abs(rx)
                        s3 += abs(ry)
            base = cell * per_cell
            acc[base + 0], acc[base + 1], acc[base + 2], acc[base + 3] = s0, s1, s2, s3
            if extended:
                acc[base + 4], acc[base + 5], acc[base + 6], acc[base + 7] = s4, s5, s6, s7
        total = 0.0
        for k in range(width):
            total += acc[k] * acc[k]
        norm = math.sqrt(total)
        if norm == 0:
            norm = 1.0
        for k in range(width):
            out[p, k] = acc[k] / norm
