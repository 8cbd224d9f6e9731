"""One servo iteration as a pure step: a frame's matches in, command and error out.

The feature source (``shared.control.features``) turns the matches into features; the law
turns them into the command: ``ibvs`` (``shared.control.law``) stacks point features into
V = −λ·L̂⁺·e, ``unicycle`` (``shared.control.unicycle``) steers a differential-drive robot
from the camera's planar pose.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from shared.config import Scenario
from shared.control.features import (
    Camera,
    Feature,
    HomographyPose,
    InlierMatches,
    Lost,
    PointFeatures,
    TransferredGrid,
)
from shared.control.law import CommandResult, ConvergenceMonitor, Ibvs, LawSettings
from shared.control.unicycle import FINAL_PX, UnicycleLaw, UnicycleSettings
from shared.geometry.camera import intrinsic_matrix, project, target_corners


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
    """Stateful in its convergence monitor and its law (the unicycle law's leg); everything
    else is a function of the frame."""

    def __init__(self, scenario: Scenario) -> None:
        c, r = scenario.control, scenario.robot
        self.control = c
        self.model = r.model
        self.K = intrinsic_matrix(scenario.camera)
        planar_limits = (r.max_linear_mps, r.max_linear_mps, r.max_angular_rps)
        arm = r.model == "panda"
        self.settings = LawSettings(
            gain=c.gain,
            gain_mode=c.gain_mode,
            gain_zero=c.gain_zero,
            gain_slope=c.gain_slope,
            interaction=c.interaction,
            max_condition=c.max_condition,
            model=r.command_model,
            camera_offset_m=r.camera_offset_m,
            limits=(r.max_linear_mps,) * 3 + (r.max_angular_rps,) * 3 if arm else planar_limits,
            sequencing_mu=c.sequencing_mu,
        )
        self.monitor = ConvergenceMonitor(c.convergence_px, c.convergence_frames)
        self.grid_xy = self._target_grid(scenario, c.grid)
        camera = Camera(self.K, scenario.target.distance_m, c.depth)
        self.law: Callable[[Sequence[Feature]], CommandResult]
        self.source: Callable[..., tuple[Feature, ...] | Lost]
        if scenario.law == "unicycle":
            cam = scenario.camera
            self.source = HomographyPose(TransferredGrid(camera, self.grid_xy))
            self.law = UnicycleLaw(
                UnicycleSettings(
                    gain=c.gain,
                    distance_m=scenario.target.distance_m,
                    camera_offset_m=r.camera_offset_m,
                    psi_max_rad=UnicycleSettings.field_of_view(cam.width, cam.cx, cam.fx),
                    phi_tol_rad=FINAL_PX * c.convergence_px / cam.fx,
                    limits=planar_limits,
                )
            )
        else:
            self.source = (
                TransferredGrid(camera, self.grid_xy)
                if c.features == "transferred"
                else InlierMatches(camera, c.weighting)
            )
            self.law = Ibvs(self.settings, scenario.run.period_s)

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
        return np.zeros(len(self.settings.limits) if self.model != "unicycle" else 2)

    def _lost(self, reason: str, started: float) -> ServoOutput:
        self.monitor.update(None)
        if isinstance(self.law, Ibvs):
            self.law.lost()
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
        features = self.source(desired_xy, current_xy, inlier, H)
        if isinstance(features, Lost):
            return self._lost(features.reason, started)
        result = self.law(features)
        points = [f for f in features if isinstance(f, PointFeatures)]
        mean_px = float(np.mean(np.concatenate([f.pixel_errors() for f in points])))
        converged = self.monitor.update(mean_px)
        ms = (time.perf_counter() - started) * 1e3
        return ServoOutput(
            result.values,
            result.error,
            mean_px,
            sum(len(f) for f in points),
            "ok",
            "; ".join(result.notes),
            converged,
            result.gain,
            ms,
        )
