"""Robust homography estimation from correspondences sorted best-first.

Backends: our ``prosac`` (Chum & Matas, CVPR 2005) and ``ransac`` (Fischler &
Bolles 1981), built from the same parts (``_robust_jit.py``: minimal solver, degeneracy
checks, inlier scoring, final refit) so that comparing them compares samplers and nothing
else, and which report their telemetry; and OpenCV's USAC (``opencv-prosac``,
``opencv-magsac``) and classic RANSAC (``opencv-ransac``), which report none. Degenerate input
(fewer than 4 points, duplicates, collinear points, NaN) gives a result with ``H=None`` and
the reason, never an exception or a garbage matrix.

Choices of ours where the paper leaves room:
- PROSAC's sample t is the paper's semi-random one: while t ≤ T'_n it is u_n plus m − 1
  points drawn uniformly from U_{n−1}, afterwards m points from U_n; the pool grows to N
  whatever n* is, so that after T_N = 200 000 samples PROSAC has become RANSAC;
- termination needs n* ≥ ``N_STAR_FLOOR`` (20, or N when smaller): without a floor the rule
  stops at n* = 5 on clean data, on a model fitted to the five best matches;
- β, the probability that a wrong model is supported by a random point, is the area of the
  threshold disc over the area of the destination points' bounding box; ψ = 0.05;
- scoring is MSAC's (Torr & Zisserman, CVIU 2000): inliers have a squared transfer error
  in the destination image under the threshold θ², and a model costs Σ min(e², θ²), so that
  of two models with as many inliers the closer fit wins; the stopping rules count inliers;
- each new best model is locally optimised (Lebeda, Matas & Chum, BMVC 2012, LO+): a few
  inner samples of its inliers, each fitted by least squares and refined by iteratively
  reweighted least squares (Tukey's biweight) under a threshold shrinking from 3θ to θ; the
  sampler and the stopping rule stay the paper's, and so does the telemetry;
- the final model is refitted by least squares (the 8-parameter DLT with h33 = 1 on
  normalised coordinates) on its inliers, again while the inlier set grows, at most
  ``REFIT_ROUNDS`` times;
- ``rng=None`` is seed 0: repeated calls give the same answer, as OpenCV's do.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass

import cv2
import numpy as np

from vservo.shared.vision import _robust_jit

OWN_METHODS = ("prosac", "ransac")
METHODS = (*OWN_METHODS, "opencv-prosac", "opencv-ransac", "opencv-magsac")
_CV_METHOD = {
    "opencv-prosac": cv2.USAC_PROSAC,
    "opencv-ransac": cv2.RANSAC,
    "opencv-magsac": cv2.USAC_MAGSAC,
}
T_N = 200_000  # samples after which PROSAC is RANSAC (the paper's and OpenCV's value)
PSI = 0.05  # non-randomness: chance support must be this unlikely (spec)
N_STAR_FLOOR = 20
REFIT_ROUNDS = 3
_STOP_REASONS = {
    _robust_jit.STOP_MAXIMALITY: "maximality",
    _robust_jit.STOP_CONFIDENCE: "confidence",
    _robust_jit.STOP_CAP: "max_iterations",
    _robust_jit.STOP_NO_MODEL: "no model with 4 inliers",
    _robust_jit.STOP_FEW_DISTINCT: "fewer than 4 distinct points",
    _robust_jit.STOP_COLLINEAR: "all points are collinear",
    _robust_jit.STOP_BAD_MODEL: "degenerate model",
}


@dataclass(frozen=True)
class HomographyResult:
    """``H`` (3, 3) float64 mapping src to dst pixels (h33 = 1), or None; ``inliers`` (N,)
    bool; ``iterations`` hypotheses (samples) drawn; ``n_star`` PROSAC's final length n*
    (N for RANSAC); ``stop_reason``: ``maximality`` (PROSAC's rule held), ``confidence``
    (RANSAC's bound), ``max_iterations``, ``converged`` (OpenCV, which says no more), or why
    there is no model; ``time_s``; ``models_verified`` samples that passed the degeneracy
    checks and were scored; ``i_min`` I_min(n*) of the non-randomness test. The last four
    telemetry fields are None for the OpenCV backends."""

    H: np.ndarray | None
    inliers: np.ndarray
    iterations: int | None
    n_star: int | None
    stop_reason: str
    time_s: float
    models_verified: int | None = None
    i_min: int | None = None

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def _malformed(src: np.ndarray, dst: np.ndarray) -> str | None:
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2:
        return f"point arrays must both be (N, 2), got {src.shape} and {dst.shape}"
    if len(src) < 4:
        return f"{len(src)} correspondences, a homography needs 4"
    if not (np.isfinite(src).all() and np.isfinite(dst).all()):
        return "non-finite coordinates"
    return None


def _degenerate(src: np.ndarray, dst: np.ndarray) -> str | None:
    code = _robust_jit.check_input(np.ascontiguousarray(src), np.ascontiguousarray(dst))
    return _STOP_REASONS[code] if code else None


def homography_is_sane(H: np.ndarray) -> bool:
    """Finite, invertible and not folding the image over (positive, bounded Jacobian ratio)."""
    if H is None or not np.all(np.isfinite(H)):
        return False
    det = np.linalg.det(H[:2, :2])
    return bool(abs(np.linalg.det(H)) > 1e-12 and 1e-3 < det < 1e3)


def _seed(rng: None | int | np.random.Generator) -> int:
    if rng is None:
        return 0
    if isinstance(rng, np.random.Generator):
        return int(rng.integers(0, 2**32 - 1))
    if isinstance(rng, int | np.integer) and not isinstance(rng, bool):
        return int(rng) % (2**32 - 1)
    raise ValueError(f"rng must be None, an int seed or a numpy Generator, got {type(rng)}")


def _estimate_compiled(
    src: np.ndarray,
    dst: np.ndarray,
    method: str,
    threshold_px: float,
    confidence: float,
    max_iterations: int,
    seed: int,
    started: float,
) -> HomographyResult:
    n = len(src)
    H = np.zeros((3, 3))
    mask = np.zeros(n, dtype=bool)
    progressive = method == "prosac"
    drawn, verified, n_star, i_min, code = _robust_jit.estimate(
        np.ascontiguousarray(src),
        np.ascontiguousarray(dst),
        threshold_px,
        confidence,
        max_iterations,
        progressive,
        float(T_N),
        PSI,
        min(n, N_STAR_FLOOR),
        REFIT_ROUNDS,
        seed,
        H,
        mask,
    )
    telemetry = {
        "iterations": int(drawn),
        "n_star": int(n_star),
        "models_verified": int(verified),
        "i_min": int(i_min) if progressive else None,
    }
    elapsed = time.perf_counter() - started
    if code >= _robust_jit.STOP_NO_MODEL or not homography_is_sane(H):
        reason = _STOP_REASONS.get(code, "degenerate model")
        return HomographyResult(
            None, np.zeros(n, dtype=bool), stop_reason=reason, time_s=elapsed, **telemetry
        )
    return HomographyResult(H, mask, stop_reason=_STOP_REASONS[code], time_s=elapsed, **telemetry)


def estimate_homography(
    src: np.ndarray,
    dst: np.ndarray,
    *,
    method: str = "prosac",
    threshold_px: float = 3.0,
    confidence: float = 0.99,
    max_iterations: int = 10000,
    rng: None | int | np.random.Generator = None,
) -> HomographyResult:
    """Robust H with dst ~ H·src from (N, 2) pixel arrays sorted best-first (PROSAC samples
    the top of the list first). ``threshold_px``: reprojection error in the dst image under
    which a point is an inlier; ``confidence``: 1 − η0 of the stopping rules; ``rng``: seed
    of our samplers (None is seed 0; OpenCV's backends have their own fixed state)."""
    if method not in METHODS:
        raise ValueError(f"unknown estimator {method!r} (available: {', '.join(METHODS)})")
    if not (threshold_px > 0 and math.isfinite(threshold_px)):
        raise ValueError(f"threshold_px must be a positive number, got {threshold_px}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")
    if max_iterations < 1:
        raise ValueError(f"max_iterations must be ≥ 1, got {max_iterations}")
    seed = _seed(rng)
    started = time.perf_counter()
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    n = len(src) if src.ndim == 2 else 0
    none = np.zeros(n, dtype=bool)
    reason = _malformed(src, dst)
    if reason is not None:
        return HomographyResult(None, none, None, None, reason, time.perf_counter() - started)
    if method in OWN_METHODS:  # the kernel checks distinctness and collinearity itself
        return _estimate_compiled(
            src, dst, method, threshold_px, confidence, max_iterations, seed, started
        )
    reason = _degenerate(src, dst)
    if reason is not None:
        return HomographyResult(None, none, None, None, reason, time.perf_counter() - started)
    H, mask = cv2.findHomography(
        src.astype(np.float32),
        dst.astype(np.float32),
        _CV_METHOD[method],
        threshold_px,
        maxIters=max_iterations,
        confidence=confidence,
    )
    elapsed = time.perf_counter() - started
    if H is None or mask is None:
        return HomographyResult(None, none, None, None, "no model found", elapsed)
    H = H / H[2, 2] if abs(H[2, 2]) > 1e-12 else H
    if not homography_is_sane(H):
        return HomographyResult(None, none, None, None, "degenerate model", elapsed)
    return HomographyResult(H, mask.reshape(-1).astype(bool), None, None, "converged", elapsed)


def warm_up() -> float:
    """Load (or compile once and cache) the estimator kernels; returns the seconds taken."""
    t0 = time.perf_counter()
    g = np.random.default_rng(0)
    src = g.uniform(0, 100, (30, 2))
    for method in OWN_METHODS:
        estimate_homography(src, src * 1.1 + 3.0, method=method)
    _degenerate(src, src)
    return time.perf_counter() - t0
