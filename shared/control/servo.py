"""One servo iteration as a pure step: inlier matches in, command and error out.

The paper's choice of features: every inlier match, the desired keypoint against its current
match (Section 4). Depth: the target is planar and faces the desired camera at
``target.distance_m``, so Z* comes from that plane; with ``depth = "homography"`` the current
depths come from the Euclidean homography (spec ibvs.md, "depth").
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from shared.config import Scenario
from shared.control.law import (
    ConvergenceMonitor,
    LawSettings,
    compute_command,
    depths_from_homography,
    euclidean_homography,
    m_estimator_weights,
    plane_depths,
)
from shared.geometry.camera import intrinsic_matrix, normalise, project, target_corners
from shared.geometry.homography import transfer

# The target plane in the desired camera frame: n*ᵀX = d*, n* along the optical axis.
DESIRED_NORMAL = np.array([0.0, 0.0, 1.0])


@dataclass(frozen=True)
class ServoOutput:
    """``values`` the command for the robot model (zeros when lost); ``error`` (2N,) e = s − s*
    in normalised coordinates; ``mean_px`` mean pixel distance between current and desired
    features (None when lost); ``status`` ok or lost; ``reason`` why lost."""

    values: np.ndarray
    error: np.ndarray
    mean_px: float | None
    n_features: int
    status: str
    reason: str
    converged: bool
    gain: float
    control_ms: float


class ServoController:
    """Stateful only in its convergence monitor; everything else is a function of the frame."""

    def __init__(self, scenario: Scenario) -> None:
        c, r = scenario.control, scenario.robot
        self.control = c
        self.model = r.model
        self.K = intrinsic_matrix(scenario.camera)
        self.distance = scenario.target.distance_m
        self.settings = LawSettings(
            gain=c.gain,
            gain_mode=c.gain_mode,
            gain_zero=c.gain_zero,
            gain_slope=c.gain_slope,
            interaction=c.interaction,
            max_condition=c.max_condition,
            model=r.model,
            camera_offset_m=r.camera_offset_m,
            limits=(r.max_linear_mps, r.max_linear_mps, r.max_angular_rps),
        )
        self.monitor = ConvergenceMonitor(c.convergence_px, c.convergence_frames)
        self.grid_xy = self._target_grid(scenario, c.grid)

    def _target_grid(self, scenario: Scenario, n: int) -> np.ndarray:
        """``features = "transferred"``: n×n points (n², 2) on the target in the desired image,
        inset by a tenth of its size from the edges."""
        corners = project(target_corners(scenario.target), self.K)  # TL, TR, BR, BL
        u = np.linspace(0.1, 0.9, n)
        a, b = np.meshgrid(u, u)
        a, b = a.ravel()[:, None], b.ravel()[:, None]
        tl, tr, br, bl = corners
        return (1 - a) * (1 - b) * tl + a * (1 - b) * tr + a * b * br + (1 - a) * b * bl

    def zero(self) -> np.ndarray:
        return np.zeros(3 if self.model == "planar3" else 2)

    def _lost(self, reason: str, started: float) -> ServoOutput:
        self.monitor.update(None)
        ms = (time.perf_counter() - started) * 1e3
        return ServoOutput(self.zero(), np.zeros(0), None, 0, "lost", reason, False, 0.0, ms)

    def step(
        self,
        desired_xy: np.ndarray,
        current_xy: np.ndarray,
        inlier: np.ndarray,
        H: np.ndarray | None,
    ) -> ServoOutput:
        """Pixels (N, 2) desired and current, ``inlier`` (N,) bool, H desired → current."""
        started = time.perf_counter()
        n = int(np.count_nonzero(inlier))
        if H is None or n < self.control.min_features:
            return self._lost(f"{n} inliers (need {self.control.min_features})", started)
        weights = None
        if self.control.features == "transferred":
            des = self.grid_xy
            cur = transfer(H, des)
            if not np.all(np.isfinite(cur)):
                return self._lost("the homography sends the target to infinity", started)
        else:
            des = np.asarray(desired_xy, np.float64)[inlier]
            cur = np.asarray(current_xy, np.float64)[inlier]
            if self.control.weighting != "none":
                residual = np.linalg.norm(transfer(H, des) - cur, axis=1)
                weights = m_estimator_weights(residual, self.control.weighting)
        s_star, s = normalise(des, self.K), normalise(cur, self.K)
        z_star = plane_depths(s_star, DESIRED_NORMAL, self.distance)
        if self.control.depth == "homography":
            He = euclidean_homography(H, self.K)
            if He is None:
                return self._lost("degenerate homography", started)
            z = depths_from_homography(He, s_star, z_star)
        else:
            z = z_star
        if not (np.all(np.isfinite(z)) and np.all(z > 0)):
            return self._lost("a feature's depth is not positive", started)
        result = compute_command(s, s_star, z, z_star, self.settings, weights)
        mean_px = float(np.mean(np.linalg.norm(cur - des, axis=1)))
        converged = self.monitor.update(mean_px)
        ms = (time.perf_counter() - started) * 1e3
        return ServoOutput(
            result.values,
            result.error,
            mean_px,
            len(des),
            "ok",
            "; ".join(result.notes),
            converged,
            result.gain,
            ms,
        )
