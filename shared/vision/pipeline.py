"""The features stage as a pure function: current features against the reference, ratio
test sorted best-first, robust homography (the paper's Figure 3). Keypoints are undistorted
to ideal pixels through the camera's lens first, the goal image's too (it was taken with the
same camera), so that the homography of a planar target holds whatever the lens."""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from vservo.shared.config import FeaturesConfig
from vservo.shared.geometry.lens import Lens
from vservo.shared.vision import matching, robust
from vservo.shared.vision.features import Detector, Features
from vservo.shared.vision.robust import HomographyResult, estimate_homography


@dataclass(frozen=True)
class FrameMatches:
    """Correspondences of one frame, best first: ``desired_xy``/``current_xy`` (N, 2) float32
    ideal pixels, ``score`` (N,) ratio, ``inlier`` (N,) bool, ``H`` (3, 3) desired → current
    or None, ``keypoints_xy`` (M, 2) current keypoints (ideal pixels), ``timings_ms``
    detect/undistort (a distorted lens's)/match/estimate,
    ``stop_reason`` and ``estimator_stats`` (telemetry, see ``messages.Matches``) of the
    estimator."""

    desired_xy: np.ndarray
    current_xy: np.ndarray
    score: np.ndarray
    inlier: np.ndarray
    H: np.ndarray | None
    keypoints_xy: np.ndarray
    timings_ms: dict[str, float]
    stop_reason: str
    estimator_stats: dict[str, float]


class FeaturePipeline:
    """Holds the detector and the reference features (raw pixels of the goal image);
    ``process(image, lens)`` per frame, ``lens`` the camera's (a pinhole when None)."""

    def __init__(self, config: FeaturesConfig, reference_image: np.ndarray) -> None:
        self.config = config
        robust.warm_up()  # load the estimator and matching kernels now, not on the first frame
        matching.warm_up()
        self.detector = Detector.of(config)
        self.reference: Features = self.detector.detect_and_describe(reference_image)
        self._ideal: tuple[Lens | None, Features] = (None, self.reference)

    def reference_in(self, lens: Lens | None) -> Features:
        """The reference features in ``lens``'s ideal pixels (undistorted once per lens)."""
        if lens is None or not lens.distorted:
            return self.reference
        if self._ideal[0] != lens:
            self._ideal = (lens, self.reference.undistorted(lens))
        return self._ideal[1]

    def process(self, image: np.ndarray, lens: Lens | None = None) -> FrameMatches:
        cfg = self.config
        t0 = time.perf_counter()
        current = self.detector.detect_and_describe(image)
        t_detect = time.perf_counter()
        reference = self.reference_in(lens)
        if lens is not None:
            current = current.undistorted(lens)
        t1 = time.perf_counter()
        m = matching.match(
            reference.descriptors,
            current.descriptors,
            ratio=cfg.ratio,
            laplacian_a=reference.laplacian if current.laplacian is not None else None,
            laplacian_b=current.laplacian if reference.laplacian is not None else None,
            threads=cfg.threads,
        )
        desired_xy = reference.xy[m.idx_a]
        current_xy = current.xy[m.idx_b]
        t2 = time.perf_counter()
        result = estimate_homography(
            desired_xy,
            current_xy,
            method=cfg.estimator,
            threshold_px=cfg.threshold_px,
            confidence=cfg.confidence,
            max_iterations=cfg.max_iterations,
        )
        t3 = time.perf_counter()
        return FrameMatches(
            desired_xy=desired_xy,
            current_xy=current_xy,
            score=m.ratio,
            inlier=result.inliers,
            H=result.H,
            keypoints_xy=current.xy,
            timings_ms={
                "detect": (t_detect - t0) * 1e3,
                **({"undistort": (t1 - t_detect) * 1e3} if lens and lens.distorted else {}),
                "match": (t2 - t1) * 1e3,
                "estimate": (t3 - t2) * 1e3,
            },
            stop_reason=result.stop_reason,
            estimator_stats=_stats(result),
        )


def _stats(result: HomographyResult) -> dict[str, float]:
    stats = {"inliers": float(result.n_inliers)}
    for name, value in (
        ("hypotheses", result.iterations),
        ("models_verified", result.models_verified),
        ("n_star", result.n_star),
        ("i_min", result.i_min),
    ):
        if value is not None:
            stats[name] = float(value)
    return stats
