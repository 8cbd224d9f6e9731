"""numba kernels for SURF's two hot loops (Bay et al., §3–4): the box-filter Hessian maps with
their 3×3×3 maxima, and orientation plus descriptor per point.

They compute what the numpy path in ``surf.py`` computes, in the same order of operations
where that is cheap (the Hessian maps agree bit for bit), so that ``tests/test_surf.py`` can
hold the two paths to each other. Compiled once and cached on disk (``cache=True``); call
``surf.warm_up()`` at process start so that no frame pays for loading or compiling.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit


@njit(cache=True, nogil=True)
def _box(ii: np.ndarray, r: int, c: int, r0: int, c0: int, r1: int, c1: int) -> float:
    """Σ I over rows [r + r0, r + r1), cols [c + c0, c + c1) of the padded integral image
    (r, c already include the padding), in the numpy path's order of operations."""
    return ii[r + r1, c + c1] - ii[r + r0, c + c1] - ii[r + r1, c + c0] + ii[r + r0, c + c0]


@njit(cache=True, nogil=True)
def hessian_layer(
    ii: np.ndarray, pad: int, side: int, step: int, weight: float, det: np.ndarray, sign: np.ndarray
) -> None:
    """Fill ``det`` (ny, nx) float64 and ``sign`` (ny, nx) int8 with det(H) and sign of the
    Laplacian of the box filter of side ``side`` sampled every ``step`` pixels (Bay et al.,
    §3.2–3.4)."""
    ny, nx = det.shape
    lobe = side // 3
    half = (side - 1) // 2
    mid = (lobe - 1) // 2
    area = float(side * side)
    for iy in range(ny):
        r = pad + iy * step
        for ix in range(nx):
            c = pad + ix * step
            dyy = _box(ii, r, c, -half, -(lobe - 1), half + 1, lobe) - 3 * _box(
                ii, r, c, -mid, -(lobe - 1), mid + 1, lobe
            )
            dxx = _box(ii, r, c, -(lobe - 1), -half, lobe, half + 1) - 3 * _box(
                ii, r, c, -(lobe - 1), -mid, lobe, mid + 1
            )
            dxy = (
                _box(ii, r, c, -lobe, -lobe, 0, 0)
                + _box(ii, r, c, 1, 1, lobe + 1, lobe + 1)
                - _box(ii, r, c, -lobe, 1, 0, lobe + 1)
                - _box(ii, r, c, 1, -lobe, lobe + 1, 0)
            )
            dxx /= area
            dyy /= area
            dxy /= area
            w = weight * dxy
            det[iy, ix] = dxx * dyy - w * w
            sign[iy, ix] = 1 if dxx + dyy >= 0 else -1


@njit(cache=True, nogil=True)
def local_maxima(stack: np.ndarray, threshold: float) -> np.ndarray:
    """(k, y, x) rows (M, 3) int64 of inner-layer samples above ``threshold`` and ≥ all 26
    neighbours in their 3×3×3 block (outside the map counts as −∞), in C order (Bay et al.,
    §3.2–3.4)."""
    n, ny, nx = stack.shape
    out = np.empty((1024, 3), np.int64)
    m = 0
    for k in range(1, n - 1):
        for y in range(ny):
            for x in range(nx):
                v = stack[k, y, x]
                if not v > threshold:
                    continue
                ok = True
                for dk in range(-1, 2):
                    for dy in range(-1, 2):
                        yy = y + dy
                        if yy < 0 or yy >= ny:
                            continue
                        for dx in range(-1, 2):
                            xx = x + dx
                            if xx < 0 or xx >= nx:
                                continue
                            if stack[k + dk, yy, xx] > v:
                                ok = False
                                break
                        if not ok:
                            break
                    if not ok:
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
def _coord(v: float, pad: int, n: int) -> tuple[int, float]:
    """Cell index and fraction of image coordinate ``v`` on a padded integral-image axis of
    length ``n``: pixels are unit squares centred on integer coordinates, so the integral
    image's index of v is v + 0.5 (+ pad); clamped to the array (zeros beyond the image)."""
    r = min(max(v + 0.5 + pad, 0.0), n - 1.0)
    r0 = min(int(r), n - 2)
    return r0, r - r0


@njit(cache=True, nogil=True)
def _at(ii: np.ndarray, r0: int, a: float, c0: int, b: float) -> float:
    """Bilinear interpolation of the integral image: Σ I over the continuous region
    above-left of the point, exact for a piecewise-constant image (Bay et al., §3.1)."""
    top = ii[r0, c0] + b * (ii[r0, c0 + 1] - ii[r0, c0])
    bottom = ii[r0 + 1, c0] + b * (ii[r0 + 1, c0 + 1] - ii[r0 + 1, c0])
    return top + a * (bottom - top)


@njit(cache=True, nogil=True)
def _haar(ii: np.ndarray, pad: int, x: float, y: float, size: float) -> tuple[float, float]:
    """Haar responses (dx, dy) of side ``size`` centred exactly at (x, y): right minus left
    half, bottom minus top half, as box sums on the integral image at fractional corners."""
    h = 0.5 * size
    hp, wp = ii.shape
    rt, at = _coord(y - h, pad, hp)
    rm, am = _coord(y, pad, hp)
    rb, ab = _coord(y + h, pad, hp)
    cl, bl = _coord(x - h, pad, wp)
    cm, bm = _coord(x, pad, wp)
    cr, br = _coord(x + h, pad, wp)
    a_tl = _at(ii, rt, at, cl, bl)
    a_tc = _at(ii, rt, at, cm, bm)
    a_tr = _at(ii, rt, at, cr, br)
    a_ml = _at(ii, rm, am, cl, bl)
    a_mr = _at(ii, rm, am, cr, br)
    a_bl = _at(ii, rb, ab, cl, bl)
    a_bc = _at(ii, rb, ab, cm, bm)
    a_br = _at(ii, rb, ab, cr, br)
    right_half = a_br - a_tr - a_bc + a_tc
    left_half = a_bc - a_tc - a_bl + a_tl
    bottom_half = a_br - a_mr - a_bl + a_ml
    top_half = a_mr - a_tr - a_ml + a_tl
    return right_half - left_half, bottom_half - top_half


@njit(cache=True, nogil=True)
def describe(
    ii: np.ndarray,
    pad: int,
    xy: np.ndarray,
    scale: np.ndarray,
    upright: bool,
    extended: bool,
    orient_i: np.ndarray,
    orient_j: np.ndarray,
    orient_w: np.ndarray,
    n_bins: int,
    bins_per_window: int,
    desc_u: np.ndarray,
    desc_v: np.ndarray,
    desc_w: np.ndarray,
    desc_cell: np.ndarray,
    angle: np.ndarray,
    out: np.ndarray,
) -> None:
    """Orientation (Bay et al., §4.1; unless ``upright``) into ``angle`` (N,) float32 and the unit
    descriptor (Bay et al., §4.2) into ``out`` (N, 64 or 128) float32 for points ``xy`` (N, 2),
    ``scale`` (N,). Sample layouts, weights and the angle bins come from the caller (the numpy
    path's), so that both paths compute the same sums in the same order."""
    n = xy.shape[0]
    m = orient_i.shape[0]
    bin_x = np.empty(n_bins)
    bin_y = np.empty(n_bins)
    two_pi = 2 * math.pi
    width = out.shape[1]
    per_cell = width // 16
    acc = np.empty(width)
    for p in range(n):
        px = np.float64(xy[p, 0])
        py = np.float64(xy[p, 1])
        s = np.float64(scale[p])
        theta = 0.0
        if not upright:
            bin_x[:] = 0.0
            bin_y[:] = 0.0
            for q in range(m):
                dx, dy = _haar(ii, pad, px + orient_i[q] * s, py + orient_j[q] * s, 4.0 * s)
                dx *= orient_w[q]
                dy *= orient_w[q]
                if dx == 0.0 and dy == 0.0:
                    continue
                a = math.atan2(dy, dx)
                if a < 0:
                    a += two_pi
                b = min(int(a / two_pi * n_bins), n_bins - 1)
                bin_x[b] += dx
                bin_y[b] += dy
            best = -1.0
            bx = 0.0
            by = 0.0
            for k in range(n_bins):
                sx = bin_x[k]
                sy = bin_y[k]
                for d in range(1, bins_per_window):
                    sx += bin_x[(k + d) % n_bins]
                    sy += bin_y[(k + d) % n_bins]
                norm2 = sx * sx + sy * sy
                if norm2 > best:
                    best = norm2
                    bx = sx
                    by = sy
            theta = math.atan2(by, bx)
        angle[p] = theta
        co = math.cos(np.float64(np.float32(theta)))
        sn = math.sin(np.float64(np.float32(theta)))
        acc[:] = 0.0
        for q in range(desc_u.shape[0]):
            u = desc_u[q]
            v = desc_v[q]
            dx, dy = _haar(ii, pad, px + s * (u * co - v * sn), py + s * (u * sn + v * co), 2.0 * s)
            rx = (dx * co + dy * sn) * desc_w[q]
            ry = (-dx * sn + dy * co) * desc_w[q]
            base = desc_cell[q] * per_cell
            if extended:
                if ry >= 0:
                    acc[base + 0] += rx
                    acc[base + 2] += abs(rx)
                else:
                    acc[base + 1] += rx
                    acc[base + 3] += abs(rx)
                if rx >= 0:
                    acc[base + 4] += ry
                    acc[base + 6] += abs(ry)
                else:
                    acc[base + 5] += ry
                    acc[base + 7] += abs(ry)
            else:
                acc[base + 0] += rx
                acc[base + 1] += ry
                acc[base + 2] += abs(rx)
                acc[base + 3] += abs(ry)
        total = 0.0
        for k in range(width):
            total += acc[k] * acc[k]
        norm = math.sqrt(total)
        if norm == 0:
            norm = 1.0
        for k in range(width):
            out[p, k] = acc[k] / norm
