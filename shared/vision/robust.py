"""Robust homography estimation from sorted correspondences.

Backends: OpenCV's USAC (``opencv-prosac``, ``opencv-magsac``) and classic RANSAC
(``opencv-ransac``). Degenerate input (fewer than 4 points, duplicates, collinear points, NaN)
gives a result with ``H=None`` and the reason, never an exception or a garbage matrix.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np

METHODS = ("opencv-prosac", "opencv-ransac", "opencv-magsac")
_CV_METHOD = {
    "opencv-prosac": cv2.USAC_PROSAC,
    "opencv-ransac": cv2.RANSAC,
    "opencv-magsac": cv2.USAC_MAGSAC,
}


@dataclass(frozen=True)
class HomographyResult:
    """``H`` (3, 3) float64 mapping src to dst pixels (h33 = 1), or None; ``inliers`` (N,)
    bool; ``iterations`` hypotheses drawn (None when the backend does not say); ``n_star`` the
    size of the final sampling pool (None for OpenCV); ``stop_reason``; ``time_s``."""

    H: np.ndarray | None
    inliers: np.ndarray
    iterations: int | None
    n_star: int | None
    stop_reason: str
    time_s: float

    @property
    def n_inliers(self) -> int:
        return int(self.inliers.sum())


def _degenerate(src: np.ndarray, dst: np.ndarray) -> str | None:
    if src.shape != dst.shape or src.ndim != 2 or src.shape[1] != 2:
        return f"point arrays must both be (N, 2), got {src.shape} and {dst.shape}"
    if len(src) < 4:
        return f"{len(src)} correspondences, a homography needs 4"
    if not (np.all(np.isfinite(src)) and np.all(np.isfinite(dst))):
        return "non-finite coordinates"
    for pts in (src, dst):
        if len(np.unique(np.round(pts, 6), axis=0)) < 4:
            return "fewer than 4 distinct points"
        centred = pts - pts.mean(axis=0)
        s = np.linalg.svd(centred, compute_uv=False)
        if s[1] <= 1e-6 * max(s[0], 1e-12):
            return "all points are collinear"
    return None


def homography_is_sane(H: np.ndarray) -> bool:
    """Finite, invertible and not folding the image over (positive, bounded Jacobian ratio)."""
    if H is None or not np.all(np.isfinite(H)):
        return False
    det = np.linalg.det(H[:2, :2])
    return bool(abs(np.linalg.det(H)) > 1e-12 and 1e-3 < det < 1e3)


def estimate_homography(
    src: np.ndarray,
    dst: np.ndarray,
    *,
    method: str = "opencv-prosac",
    threshold_px: float = 3.0,
    confidence: float = 0.99,
    max_iterations: int = 10000,
) -> HomographyResult:
    """Robust H with dst ~ H·src from (N, 2) pixel arrays sorted best-first (PROSAC samples
    the top of the list first)."""
    if method not in _CV_METHOD:
        raise ValueError(f"unknown estimator {method!r} (available: {', '.join(METHODS)})")
    started = time.perf_counter()
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    n = len(src) if src.ndim == 2 else 0
    none = np.zeros(n, dtype=bool)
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
