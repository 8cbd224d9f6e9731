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

from vservo.shared.config import Scenario
from vservo.shared.control.features import (
    Camera,
    Feature,
    HomographyPose,
    InlierMatches,
    Lost,
    PointFeatures,
    TransferredGrid,
)
from vservo.shared.control.law import CommandResult, ConvergenceMonitor, Ibvs, LawSettings
from vservo.shared.control.unicycle import FINAL_PX, UnicycleLaw, UnicycleSettings
from vservo.shared.geometry.camera import project, target_corners
from vservo.shared.geometry.lens import Lens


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


@dataclass(frozen=True)
class Frame:
    """One frame's matches (``shared.messages.Matches``): ``seq``, ``stamp`` (s), pixels
    (N, 2) of the desired and current points (ideal pixels of ``lens``), ``inlier`` (N,),
    ``H`` (3, 3) or None."""

    seq: int
    stamp: float
    desired_xy: np.ndarray
    current_xy: np.ndarray
    inlier: np.ndarray
    H: np.ndarray | None
    lens: Lens


def target_grid(scenario: Scenario, K: np.ndarray, n: int) -> np.ndarray:
    """n×n points (n², 2) on the target in the desired image (ideal pixels of K), inset by a
    tenth of its size from the edges: the transferred features (``control.features =
    "transferred"``) and the pre-flight check's points."""
    corners = project(target_corners(scenario.target), K)  # TL, TR, BR, BL
    u = np.linspace(0.1, 0.9, n)
    a, b = np.meshgrid(u, u)
    a, b = a.ravel()[:, None], b.ravel()[:, None]
    tl, tr, br, bl = corners
    return (1 - a) * (1 - b) * tl + a * (1 - b) * tr + a * b * br + (1 - a) * b * bl


class ServoController:
    """Stateful in its convergence monitor and its law (the unicycle law's leg); everything
    else is a function of the frame. ``lens``: the camera whose ideal pixels the matches are
    in (its K and image size; default ``[camera]``'s)."""

    def __init__(self, scenario: Scenario, lens: Lens | None = None) -> None:
        c, r = scenario.control, scenario.robot
        self.control = c
        self.model = r.model
        self.lens = lens if lens is not None else Lens.of_config(scenario.camera)
        self.K = self.lens.K
        self.command_limits = np.asarray(r.command_limits)
        self.settings = LawSettings(
            gain=c.gain,
            gain_mode=c.gain_mode,
            gain_zero=c.gain_zero,
            gain_slope=c.gain_slope,
            interaction=c.interaction,
            max_condition=c.max_condition,
            model=r.command_model,
            camera_offset_m=r.camera_offset_m,
            limits=r.limits,
            sequencing_mu=c.sequencing_mu,
        )
        self.monitor = ConvergenceMonitor(
            c.convergence_px, c.convergence_frames, c.convergence_twist
        )
        self.grid_xy = target_grid(scenario, self.K, c.grid)
        camera = Camera(self.K, scenario.target.distance_m, c.depth)
        self.law: Callable[[Sequence[Feature]], CommandResult]
        self.source: Callable[..., tuple[Feature, ...] | Lost]
        if scenario.law == "unicycle":
            width, cx, fx = self.lens.width, float(self.K[0, 2]), float(self.K[0, 0])
            self.source = HomographyPose(TransferredGrid(camera, self.grid_xy))
            self.law = UnicycleLaw(
                UnicycleSettings(
                    gain=c.gain,
                    distance_m=scenario.target.distance_m,
                    camera_offset_m=r.camera_offset_m,
                    psi_max_rad=UnicycleSettings.field_of_view(width, cx, fx),
                    phi_tol_rad=FINAL_PX * c.convergence_px / fx,
                    limits=(r.max_linear_mps, r.max_linear_mps, r.max_angular_rps),
                )
            )
        else:
            self.source = (
                TransferredGrid(camera, self.grid_xy)
                if c.features == "transferred"
                else InlierMatches(camera, c.weighting)
            )
            self.law = Ibvs(self.settings, scenario.run.period_s)

    def zero(self) -> np.ndarray:
        return np.zeros(len(self.command_limits))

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
        twist = float(np.max(np.abs(result.values) / self.command_limits))
        converged = self.monitor.update(mean_px, twist)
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
