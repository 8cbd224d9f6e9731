"""The numpy reference of SURF's kernels (Bay et al., §3–4): each function has the signature of
its compiled counterpart in ``_surf_jit`` and computes the same values in plain vectorised
numpy, the straightforward way, so that ``surf``'s ``engine="numpy"`` runs the same detector
through it and ``tests/test_surf.py`` holds the two to each other (the integral image, the
Hessian maps, the maxima and the refinement bit for bit; the orientation and the descriptor
to 1e-15 and to the rare tie between two angle bins).

Arrays: the integral image ``ii`` (h + 1 + 2·pad, w + 1 + 2·pad) float64 padded by ``pad``;
det maps (layers, ny, nx) float64 of the samples every ``step`` pixels; points ``xy`` (N, 2)
float32 pixels with ``scale`` (N,) float32 (s = 1.2·L/9) and ``angle`` (N,) float32 rad."""

from __future__ import annotations

import math

import numpy as np

from vservo.shared.vision._surf_jit import ATAN_A, ATAN_B


def integral(img: np.ndarray, scale: float, pad: int, out: np.ndarray, phases: np.ndarray) -> None:
    """``_surf_jit.integral``: Σ img[r < y, c < x] / scale into ``out``, padded by repeating
    the edge, and its columns split into the ``phases`` (step, rows, ⌈cols / step⌉) unless
    they have no rows."""
    ii = np.zeros((img.shape[0] + 1, img.shape[1] + 1))
    ii[1:, 1:] = (img.astype(np.float64) / scale).cumsum(0).cumsum(1)
    out[:] = np.pad(ii, pad, mode="edge")
    if phases.shape[1] > 0:
        step = phases.shape[0]
        for p in range(step):
            cols = out[:, p::step]
            phases[p, :, : cols.shape[1]] = cols


def _box(
    ii: np.ndarray,
    pad: int,
    r0: int,
    c0: int,
    r1: int,
    c1: int,
    step: int,
    y0: int,
    y1: int,
    nx: int,
) -> np.ndarray:
    """Σ I over rows [y + r0, y + r1), cols [x + c0, x + c1) at grid rows ``y0``…``y1 - 1``
    (every ``step`` pixels) and its ``nx`` columns: (y1 − y0, nx)."""

    def g(dr: int, dc: int) -> np.ndarray:
        r, c = pad + dr + y0 * step, pad + dc
        return ii[r : r + step * (y1 - y0) : step, c : c + step * nx : step]

    return g(r1, c1) - g(r0, c1) - g(r1, c0) + g(r0, c0)


def _hessian(
    ii: np.ndarray, pad: int, side: int, step: int, weight: float, y0: int, y1: int, nx: int
) -> tuple[np.ndarray, np.ndarray]:
    """det and Laplacian sign of the box-filter Hessian of side ``side`` (Bay et al.,
    §3.2–3.4) at grid rows ``y0``…``y1 - 1``."""
    lobe = side // 3
    half = (side - 1) // 2
    mid = (lobe - 1) // 2

    def box(r0: int, c0: int, r1: int, c1: int) -> np.ndarray:
        return _box(ii, pad, r0, c0, r1, c1, step, y0, y1, nx)

    # Dyy: (2l−1)-wide, L-tall box minus three times its middle lobe (weights +1, −2, +1).
    dyy = box(-half, -(lobe - 1), half + 1, lobe) - 3 * box(-mid, -(lobe - 1), mid + 1, lobe)
    dxx = box(-(lobe - 1), -half, lobe, half + 1) - 3 * box(-(lobe - 1), -mid, lobe, mid + 1)
    # Dxy: four l×l lobes around a one-pixel zero cross; top-left and bottom-right +1.
    dxy = (
        box(-lobe, -lobe, 0, 0)
        + box(1, 1, lobe + 1, lobe + 1)
        - box(-lobe, 1, 0, lobe + 1)
        - box(1, -lobe, lobe + 1, 0)
    )
    area = float(side * side)
    dxx, dyy, dxy = dxx / area, dyy / area, dxy / area
    det = dxx * dyy - (weight * dxy) ** 2
    return det, np.where(dxx + dyy >= 0, 1, -1).astype(np.int8)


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
    """``_surf_jit.hessian_octave``: rows ``y0``…``y1 - 1`` of layers ``k0``…``k1 - 1``
    (``phased`` is not needed here: numpy reads ``ii`` through strided views)."""
    nx = det.shape[2]
    for k in range(k0, k1):
        det[k, y0:y1], sign[k, y0:y1] = _hessian(ii, pad, int(sides[k]), step, weight, y0, y1, nx)


def _mapped(
    stack: np.ndarray, ii: np.ndarray, pad: int, sides: np.ndarray, step: int, weight: float
) -> np.ndarray:
    """``stack`` with its outer layers (0 and the last, which the detector does not map)
    computed."""
    full = stack.copy()
    ny, nx = stack.shape[1:]
    for k in (0, len(sides) - 1):
        full[k] = _hessian(ii, pad, int(sides[k]), step, weight, 0, ny, nx)[0]
    return full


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
    """``_surf_jit.local_maxima``: (k, y, x) rows (M, 3) int64, in C order, of the inner
    layers' samples of rows ``y0``…``y1 - 1`` above ``threshold`` and ≥ all 26 neighbours in
    their 3×3×3 block (outside the map counts as −∞)."""
    full = _mapped(stack, ii, pad, sides, step, weight)
    n, ny, nx = full.shape
    padded = np.pad(full, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    planar = np.full((n, ny, nx), -np.inf)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            np.maximum(planar, padded[:, dy : dy + ny, dx : dx + nx], out=planar)
    neighbourhood = np.maximum(np.maximum(planar[:-2], planar[1:-1]), planar[2:])
    inner = full[1:-1]
    peak = (inner > threshold) & (inner >= neighbourhood)
    peak[:, :y0] = False
    peak[:, y1:] = False
    k, y, x = np.nonzero(peak)
    return np.column_stack([k + 1, y, x]).astype(np.int64)


def _fit(
    stack: np.ndarray, k: np.ndarray, y: np.ndarray, x: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """One Newton step of the 3-D quadratic fit at interior samples (k, y, x): offsets (N, 3)
    in (layer, y, x) samples (inf where H is singular) and the interpolated response (N,).
    H is solved by Cramer's rule (its adjugate over its determinant), as the kernel does."""

    def v(dk: int, dy: int, dx: int) -> np.ndarray:
        return stack[k + dk, y + dy, x + dx]

    c = v(0, 0, 0)
    g0 = 0.5 * (v(1, 0, 0) - v(-1, 0, 0))
    g1 = 0.5 * (v(0, 1, 0) - v(0, -1, 0))
    g2 = 0.5 * (v(0, 0, 1) - v(0, 0, -1))
    h00 = v(1, 0, 0) + v(-1, 0, 0) - 2 * c
    h11 = v(0, 1, 0) + v(0, -1, 0) - 2 * c
    h22 = v(0, 0, 1) + v(0, 0, -1) - 2 * c
    h01 = 0.25 * (v(1, 1, 0) - v(1, -1, 0) - v(-1, 1, 0) + v(-1, -1, 0))
    h02 = 0.25 * (v(1, 0, 1) - v(1, 0, -1) - v(-1, 0, 1) + v(-1, 0, -1))
    h12 = 0.25 * (v(0, 1, 1) - v(0, 1, -1) - v(0, -1, 1) + v(0, -1, -1))
    a00 = h11 * h22 - h12 * h12
    a01 = h02 * h12 - h01 * h22
    a02 = h01 * h12 - h02 * h11
    a11 = h00 * h22 - h02 * h02
    a12 = h01 * h02 - h00 * h12
    a22 = h00 * h11 - h01 * h01
    det = h00 * a00 + h01 * a01 + h02 * a02
    solvable = np.abs(det) > 1e-30
    with np.errstate(divide="ignore", invalid="ignore"):
        offset = np.column_stack(
            [
                -(a00 * g0 + a01 * g1 + a02 * g2) / det,
                -(a01 * g0 + a11 * g1 + a12 * g2) / det,
                -(a02 * g0 + a12 * g1 + a22 * g2) / det,
            ]
        )
    offset[~solvable] = np.inf
    value = c + 0.5 * (g0 * offset[:, 0] + g1 * offset[:, 1] + g2 * offset[:, 2])
    return offset, value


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
    """``_surf_jit.refine`` (Bay et al., §3.2–3.4): fit the quadratic; where an offset exceeds
    0.5 sample, move to that neighbour and fit again (a peak half-way between two samples
    otherwise loses both), at most ``iterations`` times. Returns (k, y, x, dk, dy, dx) rows
    (N, 6) and the interpolated responses (N,), one row per distinct sample, by (k, y, x)."""
    if len(cand) == 0:
        return np.zeros((0, 6)), np.zeros(0)
    full = _mapped(stack, ii, pad, sides, step, weight)
    n, ny, nx = full.shape
    k, y, x = cand[:, 0].copy(), cand[:, 1].copy(), cand[:, 2].copy()
    done_rows, done_values = [], []
    for _ in range(iterations):
        inside = (k >= 1) & (k <= n - 2) & (y > 0) & (y < ny - 1) & (x > 0) & (x < nx - 1)
        k, y, x = k[inside], y[inside], x[inside]
        if len(k) == 0:
            break
        offset, value = _fit(full, k, y, x)
        ok = np.all(np.abs(offset) <= 0.5, axis=1)
        done_rows.append(np.column_stack([k[ok], y[ok], x[ok], offset[ok]]))
        done_values.append(value[ok])
        move = ~ok & np.all(np.isfinite(offset), axis=1)
        off = offset[move]
        step_to = np.where(np.abs(off) > 0.5, np.sign(off), 0).astype(int)  # toward the peak
        k, y, x = k[move] + step_to[:, 0], y[move] + step_to[:, 1], x[move] + step_to[:, 2]
    if not done_rows:
        return np.zeros((0, 6)), np.zeros(0)
    rows, values = np.concatenate(done_rows), np.concatenate(done_values)
    _, first = np.unique(rows[:, :3].astype(int), axis=0, return_index=True)
    return rows[first], values[first]


def _at(ii: np.ndarray, pad: int, y: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Σ I over the continuous region above-left of image points (y, x) (any shape), pixels
    being unit squares centred on integer coordinates: bilinear interpolation of the integral
    image, exact for a piecewise-constant image; clamped outside, which reads zeros beyond
    the image."""
    hp, wp = ii.shape
    r = np.clip(y + 0.5 + pad, 0.0, hp - 1.0)
    c = np.clip(x + 0.5 + pad, 0.0, wp - 1.0)
    r0 = np.minimum(r.astype(np.int64), hp - 2)
    c0 = np.minimum(c.astype(np.int64), wp - 2)
    a, b = r - r0, c - c0
    top = ii[r0, c0] + b * (ii[r0, c0 + 1] - ii[r0, c0])
    bottom = ii[r0 + 1, c0] + b * (ii[r0 + 1, c0 + 1] - ii[r0 + 1, c0])
    return top + a * (bottom - top)


def direction(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """``_surf_jit.direction`` on arrays, operation for operation (the kernel fuses its
    multiply-adds, so the last bit may differ): the direction of (dx, dy) in [0, 2π), atan2's
    within 0.0015 rad; (0, 0) gives 0."""
    ax, ay = np.abs(dx), np.abs(dy)
    swap = ay > ax
    big = np.where(swap, ay, ax)
    t = np.where(swap, ax, ay) / np.where(big > 0.0, big, 1.0)
    a = math.pi / 4 * t - t * (t - 1.0) * (ATAN_A + ATAN_B * t)
    a = np.where(swap, math.pi / 2 - a, a)
    a = np.where(dx < 0, math.pi - a, a)
    a = np.where(dy < 0, 2 * math.pi - a, a)
    return np.where(big > 0.0, a, 0.0)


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
    """``_surf_jit.orientation`` (Bay et al., §4.1): Haar responses of side 4s at the samples
    (``orient_i``, ``orient_j``) in units of s, weighted by ``orient_w``, binned by direction
    into ``n_bins`` bins; the angle of the longest sum over a window of ``bins_per_window``
    bins, into ``angle``."""
    s = scale.astype(np.float64)[:, None]
    px, py = xy[:, 0:1].astype(np.float64), xy[:, 1:2].astype(np.float64)
    i, j = orient_i, orient_j

    def at(y: np.ndarray, x: np.ndarray) -> np.ndarray:
        return _at(ii, pad, y, x)

    # Side 4s: the corners are 2 samples away, on the lattice p + (m, n)·s.
    left, mid, right = px + (i - 2) * s, px + i * s, px + (i + 2) * s
    top, row, bottom = py + (j - 2) * s, py + j * s, py + (j + 2) * s
    a_tl, a_tc, a_tr = at(top, left), at(top, mid), at(top, right)
    a_ml, a_mr = at(row, left), at(row, right)
    a_bl, a_bc, a_br = at(bottom, left), at(bottom, mid), at(bottom, right)
    dx = ((a_br - a_tr - a_bc + a_tc) - (a_bc - a_tc - a_bl + a_tl)) * orient_w
    dy = ((a_br - a_mr - a_bl + a_ml) - (a_mr - a_tr - a_ml + a_tl)) * orient_w
    bins = np.minimum((direction(dx, dy) / (2 * np.pi) * n_bins).astype(np.int64), n_bins - 1)
    n = len(xy)
    bin_x = np.zeros((n, n_bins))
    bin_y = np.zeros((n, n_bins))
    rows = np.repeat(np.arange(n), dx.shape[1])
    np.add.at(bin_x, (rows, bins.ravel()), dx.ravel())
    np.add.at(bin_y, (rows, bins.ravel()), dy.ravel())
    sx, sy = bin_x.copy(), bin_y.copy()
    for d in range(1, bins_per_window):
        sx += np.roll(bin_x, -d, axis=1)
        sy += np.roll(bin_y, -d, axis=1)
    best = np.argmax(sx**2 + sy**2, axis=1)
    rows = np.arange(n)
    angle[:] = np.arctan2(sy[rows, best], sx[rows, best])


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
    """``_surf_jit.descriptors`` (Bay et al., §4.2): the window of side × side cells of s
    (side² = len(``desc_w``)) rotated by ``angle``, sampled as a lattice of box sums of side s
    at the exact rotated positions; each cell's Haar responses (side 2s) are differences of
    2×2 of them, along the orientation (dx) and across it (dy), weighted by ``desc_w``; summed
    per 4×4 sub-square as (Σdx, Σdy, Σ|dx|, Σ|dy|), SURF-128 splitting them by the sign of
    the other response; unit length, into ``out`` (N, 64 or 128)."""
    n = len(xy)
    side = int(round(math.sqrt(len(desc_w))))
    per = side // 4
    s = scale.astype(np.float64)[:, None]
    theta = angle.astype(np.float64)[:, None]
    c, sn = np.cos(theta), np.sin(theta)
    grid = np.arange(side + 1) - side / 2
    uu, vv = (g.ravel() for g in np.meshgrid(grid, grid))  # lattice rows: v; columns: u
    x = xy[:, 0:1].astype(np.float64) + s * (uu * c - vv * sn)
    y = xy[:, 1:2].astype(np.float64) + s * (uu * sn + vv * c)
    half = 0.5 * s
    box = (
        _at(ii, pad, y + half, x + half)
        - _at(ii, pad, y - half, x + half)
        - _at(ii, pad, y + half, x - half)
        + _at(ii, pad, y - half, x - half)
    ).reshape(n, side + 1, side + 1)
    tl, tr = box[:, :-1, :-1], box[:, :-1, 1:]
    bl, br = box[:, 1:, :-1], box[:, 1:, 1:]
    rx = (tr + br - tl - bl).reshape(n, -1) * desc_w  # along the orientation
    ry = (bl + br - tl - tr).reshape(n, -1) * desc_w  # across it
    v, u = np.divmod(np.arange(side * side), side)
    cell = (v // per) * 4 + u // per
    onehot = np.zeros((side * side, 16))
    onehot[np.arange(side * side), cell] = 1.0
    if extended:
        parts = [
            rx * (ry >= 0),
            rx * (ry < 0),
            np.abs(rx) * (ry >= 0),
            np.abs(rx) * (ry < 0),
            ry * (rx >= 0),
            ry * (rx < 0),
            np.abs(ry) * (rx >= 0),
            np.abs(ry) * (rx < 0),
        ]
    else:
        parts = [rx, ry, np.abs(rx), np.abs(ry)]
    desc = np.stack([p @ onehot for p in parts], axis=2).reshape(n, -1)
    norm = np.linalg.norm(desc, axis=1, keepdims=True)
    out[:] = desc / np.where(norm > 0, norm, 1.0)
