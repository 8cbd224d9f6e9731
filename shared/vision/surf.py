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
  photographs it is what matches OpenCV's SURF; the paper's 2 is faster and less repeatable;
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

Two implementations of the hot loops, with the same signatures: ``engine="numba"`` (the
default, compiled kernels in ``_surf_jit``, cached on disk; call ``warm_up()`` once per
process; ``threads`` splits them over row bands and shares of the points, with the same
result) and ``engine="numpy"``, the straightforward vectorised reference in ``_surf_numpy``
they are tested against. The engine is chosen once per call (``_kernels``); everything else
(validation, the octaves, the ordering) is this module's, the same for both.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from types import ModuleType
from typing import Literal

import numpy as np

from vservo.shared.vision import _surf_jit, _surf_numpy, parallel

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
    grid = np.arange(PATCH_SIDE) - (PATCH_SIDE - 1) / 2
    u, v = np.meshgrid(grid, grid)
    u, v = u.ravel(), v.ravel()
    weight = np.exp(-(u**2 + v**2) / (2 * DESCRIPTOR_SIGMA**2))
    half, quarter = PATCH_SIDE / 2, PATCH_SIDE / 4
    cell = np.floor((v + half) / quarter).astype(np.int64) * 4 + np.floor(
        (u + half) / quarter
    ).astype(np.int64)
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
    within ``pad`` of the image is a constant-time look-up. ``halves``: also ii's columns
    split by parity (2, rows, ⌈cols / 2⌉), for the octave sampled every second pixel (else
    None)."""

    def __init__(self, img: np.ndarray, pad: int, kernels: ModuleType, halves: bool) -> None:
        self.h, self.w = img.shape
        self.pad = pad
        shape = (self.h + 1 + 2 * pad, self.w + 1 + 2 * pad)
        self.ii = np.empty(shape)
        phases = np.empty((2, shape[0], (shape[1] + 1) // 2) if halves else (2, 0, 0))
        kernels.integral(img, 255.0 if img.dtype == np.uint8 else 1.0, pad, self.ii, phases)
        self.halves: np.ndarray | None = phases if halves else None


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


def _kernels(engine: str) -> ModuleType:
    """The module of ``engine``'s kernels (``_surf_jit`` or ``_surf_numpy``)."""
    if engine not in ENGINES:
        raise ValueError(f"unknown SURF engine {engine!r} (available: {', '.join(ENGINES)})")
    return _surf_jit if engine == "numba" else _surf_numpy


def _octaves(
    ii: _Integral, params: SurfParams, kernels: ModuleType
) -> list[tuple[np.ndarray, np.ndarray, int]]:
    """Per octave: det maps (layers, ny, nx) float64, Laplacian signs (layers, ny, nx) int8
    and the sampling step, computed in one parallel section, the threads taking bands of rows
    of each as they come free (``parallel.in_shares``). Only the inner layers are mapped, the
    ones searched for maxima: the outer two of each octave are read only beside a candidate,
    where the kernels compute those samples (half the maps' work; the same values). An octave
    of step 2 reads the integral image's two column phases (``_Integral.halves``), over which
    the compiled kernel's loops vectorise."""
    out = []
    for o, sides in enumerate(filter_sides(params.n_octaves, params.n_scales)):
        step = params.initial_step * 2**o
        ny, nx = (ii.h + step - 1) // step, (ii.w + step - 1) // step
        shape = (len(sides), ny, nx)
        out.append((np.empty(shape), np.empty(shape, np.int8), step))
    filters = _filter_arrays(params.n_octaves, params.n_scales)
    phased = {1: ii.ii[None]}  # step 1: the image itself; step 2: its two phases
    if ii.halves is not None:  # made with the integral image when an octave has step 2
        phased[2] = ii.halves

    def band(o: int, y0: int, y1: int) -> None:
        stack, signs, step = out[o]
        kernels.hessian_octave(
            ii.ii,
            phased.get(step, phased[1]),
            ii.pad,
            filters[o],
            step,
            HESSIAN_WEIGHT,
            stack,
            signs,
            1,
            len(filters[o]) - 1,
            y0,
            y1,
        )

    parallel.in_shares([stack.shape[1] for stack, _, _ in out], params.threads, band)
    return out


def _candidates(
    ii: _Integral,
    octaves: list[tuple[np.ndarray, np.ndarray, int]],
    params: SurfParams,
    kernels: ModuleType,
) -> list[np.ndarray]:
    """Per octave, the (k, y, x) rows (M, 3) int64 of its 3×3×3 maxima above the threshold,
    in C order: found in one parallel section (bands of rows of every octave), then each
    octave's put back in C order, whichever thread found them."""
    found: dict[tuple[int, int], np.ndarray] = {}
    filters = _filter_arrays(params.n_octaves, params.n_scales)

    def band(o: int, y0: int, y1: int) -> None:
        stack, _, step = octaves[o]
        found[o, y0] = kernels.local_maxima(
            stack,
            ii.ii,
            ii.pad,
            filters[o],
            step,
            HESSIAN_WEIGHT,
            float(params.threshold),
            y0,
            y1,
        )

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
    kernels = _kernels(engine)
    return _detect(_integral(_image(gray), params, kernels), params, kernels)


def _integral(img: np.ndarray, params: SurfParams, kernels: ModuleType) -> _Integral:
    """Integral image padded so that every filter of every octave is a plain look-up."""
    sides = filter_sides(params.n_octaves, params.n_scales)
    halves = params.initial_step == 2 or params.n_octaves > 1  # an octave of step 2
    return _Integral(img, max(max(o) for o in sides) // 2 + 2, kernels, halves)


def _detect(ii: _Integral, params: SurfParams, kernels: ModuleType) -> SurfKeypoints:
    h, w = ii.h, ii.w
    xs, ys, ss, rs, ls = [], [], [], [], []
    octaves = _octaves(ii, params, kernels)
    for layer_sides, (stack, signs, step), cand in zip(
        _filter_arrays(params.n_octaves, params.n_scales),
        octaves,
        _candidates(ii, octaves, params, kernels),
        strict=True,
    ):
        fit, value = kernels.refine(
            stack, ii.ii, ii.pad, layer_sides, step, HESSIAN_WEIGHT, cand, REFINE_ITERATIONS
        )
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


def describe(
    gray: np.ndarray,
    keypoints: SurfKeypoints,
    params: SurfParams = SurfParams(),
    *,
    engine: Engine = "numba",
) -> SurfFeatures:
    """Orientation (unless upright) and descriptors of ``keypoints`` (Bay et al., §4.1–4.2)."""
    kernels = _kernels(engine)
    return _describe(_Integral(_image(gray), 2, kernels, False), keypoints, params, kernels)


def _describe(
    ii: _Integral, keypoints: SurfKeypoints, params: SurfParams, kernels: ModuleType
) -> SurfFeatures:
    """Each point's orientation (Bay et al., §4.1: Haar responses of side 4s at the 109
    samples i² + j² < 36 of spacing s, Gaussian σ = 2s, summed in a sliding π/3 window of 7
    of 42 angle bins; 0 when upright), then its descriptor (§4.2: the 20s window rotated by
    it, Gaussian σ = 3.3s), on shares of the points (``SurfParams.threads``)."""
    n = len(keypoints)
    angle = np.zeros(n, np.float32)
    desc = np.zeros((n, 128 if params.extended else 64), np.float32)
    if n:
        oi, oj, ow = _orientation_samples()
        _, _, dw, _ = _descriptor_samples()
        xy = np.ascontiguousarray(keypoints.xy, np.float32)
        scale = np.ascontiguousarray(keypoints.scale, np.float32)

        def points(_: int, a: int, b: int) -> None:
            if not params.upright:
                kernels.orientation(
                    ii.ii,
                    ii.pad,
                    xy[a:b],
                    scale[a:b],
                    oi,
                    oj,
                    ow,
                    ORIENTATION_BINS,
                    WINDOW_BINS,
                    angle[a:b],
                )
            kernels.descriptors(
                ii.ii, ii.pad, xy[a:b], scale[a:b], angle[a:b], params.extended, dw, desc[a:b]
            )

        parallel.in_shares([n], params.threads, points)
    return SurfFeatures(
        keypoints.xy, keypoints.scale, keypoints.response, keypoints.laplacian, angle, desc
    )


def detect_and_describe(
    gray: np.ndarray, params: SurfParams = SurfParams(), *, engine: Engine = "numba"
) -> SurfFeatures:
    """``describe(gray, detect(gray, params), params)``, on one integral image."""
    kernels = _kernels(engine)
    ii = _integral(_image(gray), params, kernels)
    return _describe(ii, _detect(ii, params, kernels), params, kernels)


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
