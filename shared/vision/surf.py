"""SURF (Bay, Ess, Tuytelaars, Van Gool, CVIU 2008), written for vservo.

Images are 2-D, uint8 or float in [0, 1]; pixel coordinates x right, y down, origin at the
centre of the top-left pixel, each pixel a unit square around its centre. Everything works
on the integral image of the image scaled to [0, 1] (Bay et al., §3.1); a box that reaches past the
border reads zeros there (the integral image is padded by repeating its last row and column,
and look-ups beyond the padding are clamped, which is the same thing).

Choices where the paper leaves room (Bay et al., §3–4); what each scored against its
alternatives is in docs/benchmarks.md ("SURF design choices"):
- detections are kept only where the largest filter of their octave fits inside the image;
- the quadratic refinement moves to the neighbouring sample when an offset exceeds 0.5 and
  fits again, three times at most, as the reference does (H solved by Cramer's rule);
- sampling step 1 in the first octave (``initial_step``), OpenCV's: on real JPEG and blurred
  photographs it is what matches OpenCV's SURF; the paper's 2 is about 0.7× the time;
- orientation: Haar responses of side 4s at the 109 samples (spacing s), read from the
  integral image by bilinear interpolation at exact, unrounded positions (exact for a
  piecewise-constant image); the paper's Gaussian σ = 2s; each response's direction to
  0.0015 rad (a polynomial arctangent, as OpenCV's fastAtan2 is one); the π/3 window slides
  over 42 angle bins (≈ 0.15 rad);
- descriptor: the 20s window rotated by the orientation is sampled as a 21×21 lattice of box
  sums of side s at exact rotated positions (bilinear as above), and each of the 20×20 Haar
  responses of side 2s is a difference of 2×2 of them, along and across the orientation (as
  OpenCV computes them from its resampled window; rounding positions to pixels, as the
  reference does, loses on rotations).

Two implementations of the hot loops: ``engine="numba"`` (the default, compiled kernels in
``_surf_jit.py``, cached on disk; call ``warm_up()`` once per process; ``threads`` splits
them over row bands and shares of the points, with the same result) and ``engine="numpy"``,
the straightforward vectorised path they are tested against. Everything else (validation,
ordering) is shared.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Literal

import numpy as np

from shared.vision import _surf_jit, parallel

HESSIAN_WEIGHT = 0.9  # the paper's Dxy weight in det(H) (Bay et al., §3.2–3.4)
ORIENTATION_BINS = 42  # the sliding window's positions, 2π/42 ≈ 0.15 rad apart (Bay et al., §4.1)
WINDOW_BINS = 7  # the window, π/3, in bins
ORIENTATION_SIGMA = 2.0  # Gaussian σ of the orientation samples, in units of s (Bay et al., §4.1)
REFINE_ITERATIONS = 3  # quadratic fits per candidate, moving toward the peak between them
PATCH_SIDE = 20  # the descriptor window, in units of s (Bay et al., §4.2)
DESCRIPTOR_SIGMA = 3.3  # Gaussian σ of the descriptor samples, in units of s (Bay et al., §4.2)
ENGINES = ("numba", "numpy")
Engine = Literal["numba", "numpy"]


def _orientation_samples() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The 109 sample offsets (i, j), i² + j² < 36, in units of s, and their weights."""
    i, j = np.meshgrid(np.arange(-6, 7), np.arange(-6, 7))
    inside = i**2 + j**2 < 36
    i, j = i[inside].astype(np.float64), j[inside].astype(np.float64)
    return i, j, np.exp(-(i**2 + j**2) / (2 * ORIENTATION_SIGMA**2))


def _descriptor_samples() -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The 20×20 sample centres (u along the orientation, v across) in units of s, their
    weights and the 4×4 sub-square (0…15, row-major in v, u) each falls in."""
    grid = np.arange(20) - 9.5
    u, v = np.meshgrid(grid, grid)
    u, v = u.ravel(), v.ravel()
    weight = np.exp(-(u**2 + v**2) / (2 * DESCRIPTOR_SIGMA**2))
    cell = np.floor((v + 10) / 5).astype(np.int64) * 4 + np.floor((u + 10) / 5).astype(np.int64)
    return u, v, weight, cell


@dataclass(frozen=True)
class SurfParams:
    """``threshold``: det of the Hessian, image in [0, 1], responses divided by the filter
    area (the paper's units). ``initial_step``: sampling step of octave 1 (doubled per
    octave). ``max_features``: keep the strongest N. ``threads``: how many threads the
    numba engine's kernels run on (row bands of the Hessian maps, shares of the points to
    describe); the result is the same whatever the count."""

    threshold: float = 2e-4
    n_octaves: int = 4
    n_scales: int = 4
    initial_step: int = 1
    upright: bool = False
    extended: bool = False
    max_features: int | None = None
    threads: int = 1

    def __post_init__(self) -> None:
        if not (self.threshold >= 0 and math.isfinite(self.threshold)):
            raise ValueError(f"threshold must be a finite number ≥ 0, got {self.threshold}")
        if not 1 <= self.n_octaves <= 6:
            raise ValueError(f"n_octaves must be 1…6, got {self.n_octaves}")
        if not 3 <= self.n_scales <= 8:
            raise ValueError(
                f"n_scales must be 3…8 (two for the 3×3×3 search), got {self.n_scales}"
            )
        if self.initial_step not in (1, 2):
            raise ValueError(f"initial_step must be 1 or 2, got {self.initial_step}")
        if not 1 <= self.threads <= 64:
            raise ValueError(f"threads must be 1…64, got {self.threads}")
        if self.max_features is not None and self.max_features < 1:
            raise ValueError(f"max_features must be ≥ 1 or None, got {self.max_features}")


@dataclass(frozen=True)
class SurfKeypoints:
    """``xy`` (N, 2) float32 pixels; ``scale`` (N,) float32, s = 1.2·L/9; ``response`` (N,)
    float32 det of the Hessian; ``laplacian`` (N,) int8, ±1; rows strongest first."""

    xy: np.ndarray
    scale: np.ndarray
    response: np.ndarray
    laplacian: np.ndarray

    def __len__(self) -> int:
        return int(self.xy.shape[0])


@dataclass(frozen=True)
class SurfFeatures(SurfKeypoints):
    """Keypoints plus ``angle`` (N,) float32 radians (0 when upright; measured from the x axis
    toward y, i.e. clockwise on screen) and ``descriptors`` (N, 64 or 128) float32, unit L2."""

    angle: np.ndarray
    descriptors: np.ndarray


def _image(gray: np.ndarray) -> np.ndarray:
    """Validate: uint8 (kept as it is: the integral image scales it to [0, 1] as it sums) or
    float64 in [0, 1]."""
    a = np.asarray(gray)
    if a.ndim != 2:
        raise ValueError(f"SURF needs a 2-D grey image, got shape {a.shape}")
    if min(a.shape) < 32:
        raise ValueError(f"image {a.shape[1]}x{a.shape[0]} is too small for SURF (32x32 at least)")
    if a.dtype == np.uint8:
        return np.ascontiguousarray(a)
    if a.dtype.kind != "f":
        raise ValueError(f"expected uint8 or float in [0, 1], got {a.dtype}")
    if not np.all(np.isfinite(a)):
        raise ValueError("image contains NaN or Inf")
    if a.min() < 0 or a.max() > 1:
        raise ValueError(f"float image must lie in [0, 1], got [{a.min():.3g}, {a.max():.3g}]")
    return np.ascontiguousarray(a, np.float64)


class _Integral:
    """Integral image ii[y, x] = Σ I[r < y, c < x] (Bay et al., §3.1) of ``img`` from
    ``_image`` (uint8 counts as v / 255), padded by ``pad`` on every side so that any box
    within ``pad`` of the image is a constant-time look-up; the numba engine builds the same
    array in one pass over the pixels. ``halves``: also ii's columns split by parity
    (2, rows, ⌈cols / 2⌉), for the octave sampled every second pixel (numba engine; else
    None)."""

    def __init__(self, img: np.ndarray, pad: int, engine: Engine, halves: bool = False) -> None:
        self.h, self.w = img.shape
        self.pad = pad
        self.halves: np.ndarray | None = None
        scale = 255.0 if img.dtype == np.uint8 else 1.0
        if engine == "numba":
            shape = (self.h + 1 + 2 * pad, self.w + 1 + 2 * pad)
            self.ii = np.empty(shape)
            phases = np.empty((2, shape[0], (shape[1] + 1) // 2) if halves else (2, 0, 0))
            _surf_jit.integral(img, scale, pad, self.ii, phases)
            self.halves = phases if halves else None
            return
        ii = np.zeros((img.shape[0] + 1, img.shape[1] + 1))
        ii[1:, 1:] = (img.astype(np.float64) / scale).cumsum(0).cumsum(1)
        self.ii = np.pad(ii, pad, mode="edge")

    def grid(self, dr: int, dc: int, step: int, ny: int, nx: int) -> np.ndarray:
        """ii at (y + dr, x + dc) for the sample grid y = 0, step, …; x likewise: (ny, nx)."""
        r0, c0 = self.pad + dr, self.pad + dc
        return self.ii[r0 : r0 + step * ny : step, c0 : c0 + step * nx : step]

    def box_grid(
        self, r0: int, c0: int, r1: int, c1: int, step: int, ny: int, nx: int
    ) -> np.ndarray:
        """Σ I over rows [y + r0, y + r1), cols [x + c0, x + c1) at every grid sample."""
        g = self.grid
        return (
            g(r1, c1, step, ny, nx)
            - g(r0, c1, step, ny, nx)
            - g(r1, c0, step, ny, nx)
            + g(r0, c0, step, ny, nx)
        )

    def at(self, y: np.ndarray, x: np.ndarray) -> np.ndarray:
        """Σ I over the continuous region above-left of image points (y, x) (any shape),
        pixels being unit squares centred on integer coordinates: bilinear interpolation of
        the integral image, exact for a piecewise-constant image; clamped outside, which
        reads zeros beyond the image."""
        hp, wp = self.ii.shape
        r = np.clip(y + 0.5 + self.pad, 0.0, hp - 1.0)
        c = np.clip(x + 0.5 + self.pad, 0.0, wp - 1.0)
        r0 = np.minimum(r.astype(np.int64), hp - 2)
        c0 = np.minimum(c.astype(np.int64), wp - 2)
        a, b = r - r0, c - c0
        ii = self.ii
        top = ii[r0, c0] + b * (ii[r0, c0 + 1] - ii[r0, c0])
        bottom = ii[r0 + 1, c0] + b * (ii[r0 + 1, c0 + 1] - ii[r0 + 1, c0])
        return top + a * (bottom - top)


def filter_sides(n_octaves: int, n_scales: int) -> list[list[int]]:
    """Filter sides L per octave: 9, 15, 21, 27 | 15, 27, 39, 51 | … (Bay et al., §3.2–3.4)."""
    return [[3 * (2**o * k + 1) for k in range(1, n_scales + 1)] for o in range(1, n_octaves + 1)]


@functools.cache
def _filter_arrays(n_octaves: int, n_scales: int) -> tuple[np.ndarray, ...]:
    """``filter_sides`` per octave as read-only int64 arrays, the numba kernels' argument."""
    out = tuple(np.asarray(f, np.int64) for f in filter_sides(n_octaves, n_scales))
    for a in out:
        a.flags.writeable = False
    return out


def _hessian_grid(
    ii: _Integral, L: int, step: int, ny: int, nx: int
) -> tuple[np.ndarray, np.ndarray]:
    """det and Laplacian sign of the box-filter Hessian of side L on the sample grid."""
    lobe = L // 3
    half = (L - 1) // 2
    mid = (lobe - 1) // 2
    box = ii.box_grid
    # Dyy: (2l−1)-wide, L-tall box minus three times its middle lobe (weights +1, −2, +1).
    dyy = box(-half, -(lobe - 1), half + 1, lobe, step, ny, nx) - 3 * box(
        -mid, -(lobe - 1), mid + 1, lobe, step, ny, nx
    )
    dxx = box(-(lobe - 1), -half, lobe, half + 1, step, ny, nx) - 3 * box(
        -(lobe - 1), -mid, lobe, mid + 1, step, ny, nx
    )
    # Dxy: four l×l lobes around a one-pixel zero cross; top-left and bottom-right +1.
    dxy = (
        box(-lobe, -lobe, 0, 0, step, ny, nx)
        + box(1, 1, lobe + 1, lobe + 1, step, ny, nx)
        - box(-lobe, 1, 0, lobe + 1, step, ny, nx)
        - box(1, -lobe, lobe + 1, 0, step, ny, nx)
    )
    area = float(L * L)
    dxx, dyy, dxy = dxx / area, dyy / area, dxy / area
    det = dxx * dyy - (HESSIAN_WEIGHT * dxy) ** 2
    return det, np.where(dxx + dyy >= 0, 1, -1).astype(np.int8)


def _local_maxima(stack: np.ndarray, threshold: float) -> np.ndarray:
    """Indices (k, y, x) of samples of the inner layers above ``threshold`` and ≥ all 26
    neighbours in their 3×3×3 block (Bay et al., §3.2–3.4); ``stack`` is (layers, ny, nx)."""
    n, ny, nx = stack.shape
    padded = np.pad(stack, ((0, 0), (1, 1), (1, 1)), constant_values=-np.inf)
    planar = np.full((n, ny, nx), -np.inf)
    for dy in (0, 1, 2):
        for dx in (0, 1, 2):
            np.maximum(planar, padded[:, dy : dy + ny, dx : dx + nx], out=planar)
    neighbourhood = np.maximum(np.maximum(planar[:-2], planar[1:-1]), planar[2:])
    inner = stack[1:-1]
    k, y, x = np.nonzero((inner > threshold) & (inner >= neighbourhood))
    return np.column_stack([k + 1, y, x])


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


def _refine(
    stack: np.ndarray, idx: np.ndarray, iterations: int = REFINE_ITERATIONS
) -> tuple[np.ndarray, np.ndarray]:
    """Sub-sample position of each candidate (Bay et al., §3.2–3.4): fit the quadratic; where an
    offset
    exceeds 0.5 sample, move to that neighbour and fit again, as the reference does (a peak
    half-way between two samples otherwise loses both), at most ``iterations`` times.
    Returns (k, y, x, dk, dy, dx) rows (N, 6) and the interpolated responses (N,), one row
    per distinct sample."""
    n, ny, nx = stack.shape
    k, y, x = idx[:, 0].copy(), idx[:, 1].copy(), idx[:, 2].copy()
    done_rows, done_values = [], []
    for _ in range(iterations):
        inside = (k >= 1) & (k <= n - 2) & (y > 0) & (y < ny - 1) & (x > 0) & (x < nx - 1)
        k, y, x = k[inside], y[inside], x[inside]
        if len(k) == 0:
            break
        offset, value = _fit(stack, k, y, x)
        ok = np.all(np.abs(offset) <= 0.5, axis=1)
        done_rows.append(np.column_stack([k[ok], y[ok], x[ok], offset[ok]]))
        done_values.append(value[ok])
        move = ~ok & np.all(np.isfinite(offset), axis=1)
        off = offset[move]
        step = np.where(np.abs(off) > 0.5, np.sign(off), 0).astype(int)  # toward the peak
        k, y, x = k[move] + step[:, 0], y[move] + step[:, 1], x[move] + step[:, 2]
    if not done_rows:
        return np.zeros((0, 6)), np.zeros(0)
    rows, values = np.concatenate(done_rows), np.concatenate(done_values)
    _, first = np.unique(rows[:, :3].astype(int), axis=0, return_index=True)
    return rows[first], values[first]


def _check_engine(engine: str) -> None:
    if engine not in ENGINES:
        raise ValueError(f"unknown SURF engine {engine!r} (available: {', '.join(ENGINES)})")


def _octaves(
    ii: _Integral, params: SurfParams, engine: Engine
) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Per octave: det maps (layers, ny, nx) float64, Laplacian signs (layers, ny, nx) int8
    and the sampling step. The numba engine computes every octave in one parallel section,
    the threads taking bands of rows of each as they come free (``parallel.in_shares``). It
    maps only the inner layers, the ones searched for maxima: the outer two of each octave
    are read only beside a candidate, and ``_surf_jit.det_at`` computes those samples (half
    the maps' work; the same values). An octave of step 2 reads the integral image's two column
    phases (``_Integral.halves``, split as the integral image is made): its loops then
    vectorise, 2.8× faster than over strided columns (4.8 → 1.7 ms, one thread)."""
    out = []
    for o, sides in enumerate(filter_sides(params.n_octaves, params.n_scales)):
        step = params.initial_step * 2**o
        ny, nx = (ii.h + step - 1) // step, (ii.w + step - 1) // step
        if engine == "numpy":
            maps = [_hessian_grid(ii, L, step, ny, nx) for L in sides]
            out.append((np.stack([m[0] for m in maps]), np.stack([m[1] for m in maps]), step))
        else:
            shape = (len(sides), ny, nx)
            out.append((np.empty(shape), np.empty(shape, np.int8), step))
    if engine == "numba":
        filters = _filter_arrays(params.n_octaves, params.n_scales)
        phased = {1: ii.ii[None]}  # step 1: the image itself; step 2: its two phases
        if ii.halves is not None:  # made with the integral image when an octave has step 2
            phased[2] = ii.halves

        def band(o: int, y0: int, y1: int) -> None:
            stack, signs, step = out[o]
            _surf_jit.hessian_octave(
                ii.ii, phased.get(step, phased[1]), ii.pad, filters[o], step, HESSIAN_WEIGHT,
                stack, signs, 1, len(filters[o]) - 1, y0, y1,
            )  # fmt: skip

        parallel.in_shares([stack.shape[1] for stack, _, _ in out], params.threads, band)
    return out


def _candidates(
    ii: _Integral,
    octaves: list[tuple[np.ndarray, np.ndarray, int]],
    params: SurfParams,
    engine: Engine,
) -> list[np.ndarray]:
    """Per octave, the (k, y, x) rows (M, 3) int64 of its 3×3×3 maxima above the threshold,
    in C order. The numba engine finds them in one parallel section (bands of rows of every
    octave), then puts each octave's back in C order, whichever thread found them."""
    if engine == "numpy":
        return [_local_maxima(stack, params.threshold) for stack, _, _ in octaves]
    found: dict[tuple[int, int], np.ndarray] = {}

    filters = _filter_arrays(params.n_octaves, params.n_scales)

    def band(o: int, y0: int, y1: int) -> None:
        stack, _, step = octaves[o]
        found[o, y0] = _surf_jit.local_maxima(
            stack, ii.ii, ii.pad, filters[o], step, HESSIAN_WEIGHT, float(params.threshold),
            y0, y1,
        )  # fmt: skip

    parallel.in_shares([stack.shape[1] for stack, _, _ in octaves], params.threads, band)
    out = []
    for o in range(len(octaves)):
        cand = np.concatenate([found[key] for key in sorted(found) if key[0] == o])
        out.append(cand[np.lexsort((cand[:, 2], cand[:, 1], cand[:, 0]))])
    return out


def detect(
    gray: np.ndarray, params: SurfParams = SurfParams(), *, engine: Engine = "numba"
) -> SurfKeypoints:
    """Fast-Hessian interest points (Bay et al., §3.2–3.4), strongest first."""
    _check_engine(engine)
    return _detect(_integral(_image(gray), params, engine), params, engine)


def _integral(img: np.ndarray, params: SurfParams, engine: Engine) -> _Integral:
    """Integral image padded so that every filter of every octave is a plain look-up."""
    sides = filter_sides(params.n_octaves, params.n_scales)
    halves = params.initial_step == 2 or params.n_octaves > 1  # an octave of step 2
    return _Integral(img, max(max(o) for o in sides) // 2 + 2, engine, halves)


def _detect(ii: _Integral, params: SurfParams, engine: Engine) -> SurfKeypoints:
    h, w = ii.h, ii.w
    xs, ys, ss, rs, ls = [], [], [], [], []
    octaves = _octaves(ii, params, engine)
    for layer_sides, (stack, signs, step), cand in zip(
        _filter_arrays(params.n_octaves, params.n_scales),
        octaves,
        _candidates(ii, octaves, params, engine),
        strict=True,
    ):
        if engine == "numpy":
            fit, value = _refine(stack, cand) if len(cand) else (np.zeros((0, 6)), np.zeros(0))
        else:
            fit, value = _surf_jit.refine(
                stack, ii.ii, ii.pad, layer_sides, step, HESSIAN_WEIGHT,
                cand, REFINE_ITERATIONS,
            )  # fmt: skip
        if len(fit) == 0:
            continue
        k = fit[:, 0].astype(int)
        yi, xi = fit[:, 1].astype(int), fit[:, 2].astype(int)
        spacing = layer_sides[1] - layer_sides[0]
        L = layer_sides[k] + fit[:, 3] * spacing
        px = (xi + fit[:, 5]) * step
        py = (yi + fit[:, 4]) * step
        # Keep only points whose largest filter of the octave fits inside the image.
        margin = (layer_sides[-1] - 1) / 2
        keep = (px >= margin) & (px <= w - 1 - margin) & (py >= margin) & (py <= h - 1 - margin)
        xs.append(px[keep])
        ys.append(py[keep])
        ss.append(1.2 * L[keep] / 9.0)
        rs.append(value[keep])
        ls.append(signs[k[keep], yi[keep], xi[keep]])
    if not xs:
        z = np.zeros(0, np.float32)
        return SurfKeypoints(np.zeros((0, 2), np.float32), z, z.copy(), np.zeros(0, np.int8))
    xy = np.column_stack([np.concatenate(xs), np.concatenate(ys)]).astype(np.float32)
    scale = np.concatenate(ss).astype(np.float32)
    response = np.concatenate(rs).astype(np.float32)
    lap = np.concatenate(ls).astype(np.int8)
    order = np.lexsort((xy[:, 0], xy[:, 1], -response))  # strongest first, ties by position
    if params.max_features is not None:
        order = order[: params.max_features]
    return SurfKeypoints(xy[order], scale[order], response[order], lap[order])


def _haar_box(
    ii: _Integral,
    left: np.ndarray,
    x: np.ndarray,
    right: np.ndarray,
    t: np.ndarray,
    y: np.ndarray,
    b: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Haar wavelet responses (dx, dy: right minus left half, bottom minus top half) of the
    box with columns ``left``, ``x``, ``right`` and rows ``t``, ``y``, ``b`` (its edges and
    its centre lines), at exact, unrounded positions."""
    at = ii.at
    a_tl, a_tc, a_tr = at(t, left), at(t, x), at(t, right)
    a_ml, a_mr = at(y, left), at(y, right)
    a_bl, a_bc, a_br = at(b, left), at(b, x), at(b, right)
    right_half = a_br - a_tr - a_bc + a_tc
    left_half = a_bc - a_tc - a_bl + a_tl
    bottom_half = a_br - a_mr - a_bl + a_ml
    top_half = a_mr - a_tr - a_ml + a_tl
    return right_half - left_half, bottom_half - top_half


def _angle(dx: np.ndarray, dy: np.ndarray) -> np.ndarray:
    """``_surf_jit.direction`` on arrays, operation for operation (the kernel fuses its
    multiply-adds, so the last bit may differ): the direction of (dx, dy) in [0, 2π), atan2's
    within 0.0015 rad."""
    j = _surf_jit
    ax, ay = np.abs(dx), np.abs(dy)
    swap = ay > ax
    big = np.where(swap, ay, ax)
    t = np.where(swap, ax, ay) / np.where(big > 0.0, big, 1.0)
    a = math.pi / 4 * t - t * (t - 1.0) * (j.ATAN_A + j.ATAN_B * t)
    a = np.where(swap, math.pi / 2 - a, a)
    a = np.where(dx < 0, math.pi - a, a)
    a = np.where(dy < 0, 2 * math.pi - a, a)
    return np.where(big > 0.0, a, 0.0)


def _orientation(ii: _Integral, kp: SurfKeypoints) -> np.ndarray:
    """Dominant orientation per point (Bay et al., §4.1): Haar responses of side 4s at the 109
    samples
    with i² + j² < 36 (spacing s), Gaussian σ = 2s as the paper says, summed in a sliding π/3
    window; the angle of the longest sum. The window slides over 42 angle bins of 2π/42 and
    spans 7 of them (π/3 exactly), so each sample is binned once."""
    i, j, weight = _orientation_samples()
    s = kp.scale.astype(np.float64)[:, None]
    px, py = kp.xy[:, 0:1].astype(np.float64), kp.xy[:, 1:2].astype(np.float64)
    # Side 4s: the corners are 2 samples away, on the lattice p + (m, n)·s.
    dx, dy = _haar_box(
        ii, px + (i - 2) * s, px + i * s, px + (i + 2) * s, py + (j - 2) * s, py + j * s,
        py + (j + 2) * s,
    )  # fmt: skip
    dx, dy = dx * weight, dy * weight
    ang = _angle(dx, dy)  # [0, 2π)
    bins = np.minimum((ang / (2 * np.pi) * ORIENTATION_BINS).astype(np.int64), ORIENTATION_BINS - 1)
    n = len(kp)
    bin_x = np.zeros((n, ORIENTATION_BINS))
    bin_y = np.zeros((n, ORIENTATION_BINS))
    rows = np.repeat(np.arange(n), dx.shape[1])
    np.add.at(bin_x, (rows, bins.ravel()), dx.ravel())
    np.add.at(bin_y, (rows, bins.ravel()), dy.ravel())
    sx, sy = bin_x.copy(), bin_y.copy()
    for d in range(1, WINDOW_BINS):
        sx += np.roll(bin_x, -d, axis=1)
        sy += np.roll(bin_y, -d, axis=1)
    best = np.argmax(sx**2 + sy**2, axis=1)
    rows = np.arange(n)
    return np.arctan2(sy[rows, best], sx[rows, best]).astype(np.float32)


def _descriptors(
    ii: _Integral, xy: np.ndarray, scale: np.ndarray, angle: np.ndarray, extended: bool
) -> np.ndarray:
    """The 4×4×(Σdx, Σdy, Σ|dx|, Σ|dy|) descriptor (Bay et al., §4.2) of points ``xy`` (N, 2),
    ``scale`` (N,), ``angle`` (N,): a 20s window rotated by the angle, sampled as a 21×21
    lattice (spacing s) of box sums of side s at the exact rotated positions; the Haar
    responses of side 2s at the 20×20 cell centres are differences of 2×2 of them, along the
    orientation (dx) and across it (dy), weighted by a Gaussian of σ = 3.3s. SURF-128 splits
    the sums by the sign of the other response."""
    n = len(xy)
    _, _, weight, cell = _descriptor_samples()
    s = scale.astype(np.float64)[:, None]
    c, sn = np.cos(angle.astype(np.float64))[:, None], np.sin(angle.astype(np.float64))[:, None]
    grid = np.arange(PATCH_SIDE + 1) - PATCH_SIDE / 2
    uu, vv = (g.ravel() for g in np.meshgrid(grid, grid))  # lattice rows: v; columns: u
    x = xy[:, 0:1].astype(np.float64) + s * (uu * c - vv * sn)
    y = xy[:, 1:2].astype(np.float64) + s * (uu * sn + vv * c)
    half = 0.5 * s
    at = ii.at
    box = (at(y + half, x + half) - at(y - half, x + half) - at(y + half, x - half)
           + at(y - half, x - half)).reshape(n, PATCH_SIDE + 1, PATCH_SIDE + 1)  # fmt: skip
    tl, tr = box[:, :-1, :-1], box[:, :-1, 1:]
    bl, br = box[:, 1:, :-1], box[:, 1:, 1:]
    rx = (tr + br - tl - bl).reshape(n, -1) * weight  # along the orientation
    ry = (bl + br - tl - tr).reshape(n, -1) * weight  # across it
    onehot = np.zeros((400, 16))
    onehot[np.arange(400), cell] = 1.0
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
    sums = np.stack([p @ onehot for p in parts], axis=2)  # (n, 16 cells, 4 or 8)
    desc = sums.reshape(n, -1)
    norm = np.linalg.norm(desc, axis=1, keepdims=True)
    return (desc / np.where(norm > 0, norm, 1.0)).astype(np.float32)


def describe(
    gray: np.ndarray,
    keypoints: SurfKeypoints,
    params: SurfParams = SurfParams(),
    *,
    engine: Engine = "numba",
) -> SurfFeatures:
    """Orientation (unless upright) and descriptors of ``keypoints`` (Bay et al., §4.1–4.2)."""
    _check_engine(engine)
    return _describe(_Integral(_image(gray), 2, engine), keypoints, params, engine)


def _describe(
    ii: _Integral, keypoints: SurfKeypoints, params: SurfParams, engine: Engine
) -> SurfFeatures:
    n = len(keypoints)
    width = 128 if params.extended else 64
    if engine == "numba":
        angle = np.zeros(n, np.float32)
        desc = np.zeros((n, width), np.float32)
        if n:
            oi, oj, ow = _orientation_samples()
            _, _, dw, _ = _descriptor_samples()
            xy = np.ascontiguousarray(keypoints.xy, np.float32)
            scale = np.ascontiguousarray(keypoints.scale, np.float32)

            def points(_: int, a: int, b: int) -> None:
                _surf_jit.describe(
                    ii.ii, ii.pad, xy[a:b], scale[a:b], params.upright, params.extended,
                    oi, oj, ow, ORIENTATION_BINS, WINDOW_BINS, dw, angle[a:b], desc[a:b],
                )  # fmt: skip

            parallel.in_shares([n], params.threads, points)
    else:
        if n == 0 or params.upright:
            angle = np.zeros(n, np.float32)
        else:
            angle = _orientation(ii, keypoints)
        desc = (
            _descriptors(ii, keypoints.xy, keypoints.scale, angle, params.extended)
            if n
            else np.zeros((0, width), np.float32)
        )
    return SurfFeatures(
        keypoints.xy, keypoints.scale, keypoints.response, keypoints.laplacian, angle, desc
    )


def detect_and_describe(
    gray: np.ndarray, params: SurfParams = SurfParams(), *, engine: Engine = "numba"
) -> SurfFeatures:
    """``describe(gray, detect(gray, params), params)``, on one integral image."""
    _check_engine(engine)
    ii = _integral(_image(gray), params, engine)
    return _describe(ii, _detect(ii, params, engine), params, engine)


def warm_up() -> float:
    """Load (or, the first time on a machine, compile and cache) the numba kernels by running
    them once on a small synthetic image; returns the seconds it took. Services call it at
    start so that no frame pays for it."""
    import time

    t0 = time.perf_counter()
    y, x = np.mgrid[0:96, 0:96]
    blob = 0.2 + 0.6 * np.exp(-((x - 48.0) ** 2 + (y - 48.0) ** 2) / (2 * 4.0**2))
    for image in (blob, np.round(blob * 255).astype(np.uint8)):  # the kernels of both types
        detect_and_describe(image, SurfParams(threshold=1e-6, n_octaves=1))
    return time.perf_counter() - t0
