"""The control law V = −λ·L̂⁺·e (the paper's eqs. 5–6), its gains, the damped
pseudo-inverse, saturation, depth estimates and the convergence test.

Everything here is a pure function of arrays: points in normalised image coordinates (N, 2),
depths in metres (N,), twists in the current camera frame. ``Ibvs`` adds the one state the
law may have: task sequencing's first velocity.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from vservo.shared.control.features import Feature, Interaction, PointFeatures
from vservo.shared.control.interaction import CAMERA6_COLUMNS, PLANAR3_COLUMNS
from vservo.shared.geometry.kinematics import saturate, unicycle_jacobian


def adaptive_gain(error_norm: float, gain_zero: float, gain_inf: float, slope: float) -> float:
    """λ(‖e‖) = (λ0 − λ∞)·exp(−λ'0·‖e‖/(λ0 − λ∞)) + λ∞: λ0 at ‖e‖ = 0, λ∞ far away, with
    slope λ'0 at zero (ViSP's vpAdaptiveGain). Constant λ∞ when λ0 = λ∞."""
    span = gain_zero - gain_inf
    if span <= 0:
        return gain_inf
    return span * math.exp(-slope * error_norm / span) + gain_inf


def damped_pinv(L: np.ndarray, max_condition: float) -> tuple[np.ndarray, float]:
    """Pseudo-inverse of L (m, n) through its SVD, and L's condition number.

    Well conditioned (σmax/σmin ≤ ``max_condition``): the Moore–Penrose inverse. Otherwise
    Tikhonov damping σ/(σ² + μ²) with μ = σmax/``max_condition``, which bounds the gain of the
    weakest direction instead of letting it explode. A rank-0 matrix gives zeros.
    """
    U, s, Vt = np.linalg.svd(L, full_matrices=False)
    if s.size == 0 or s[0] <= 0:
        return np.zeros((L.shape[1], L.shape[0])), math.inf
    cond = float(s[0] / s[-1]) if s[-1] > 0 else math.inf
    if cond <= max_condition:
        inv_s = 1.0 / s
    else:
        mu = s[0] / max_condition
        inv_s = s / (s * s + mu * mu)
    return (Vt.T * inv_s) @ U.T, cond


@dataclass(frozen=True)
class LawSettings:
    """Options of ``compute_command`` (see ``shared.config.ControlConfig``)."""

    gain: float = 1.0
    gain_mode: Literal["constant", "adaptive"] = "constant"
    gain_zero: float = 2.0
    gain_slope: float = 30.0
    interaction: Interaction = "desired"
    max_condition: float = 1e4
    model: Literal["planar3", "unicycle", "camera6"] = "planar3"
    camera_offset_m: float = 0.0
    # |component| limits of the camera twist the robot takes: planar3 and unicycle (vx, vz, ωy),
    # camera6 (vx, vy, vz, ωx, ωy, ωz); m/s and rad/s.
    limits: tuple[float, ...] = (0.25, 0.25, 0.6)
    # Task sequencing's μ (1/s); 0: off.
    sequencing_mu: float = 0.0

    def __post_init__(self) -> None:
        n = len(CAMERA6_COLUMNS if self.model == "camera6" else PLANAR3_COLUMNS)
        if len(self.limits) != n:
            raise ValueError(f"a {self.model} law takes {n} limits, got {len(self.limits)}")


@dataclass
class CommandResult:
    """``values``: planar3 (vx, vz, ωy), unicycle (v, ω) or camera6 (vx, vy, vz, ωx, ωy, ωz)
    after saturation; ``twist`` the camera twist they produce (planar: (vx, vz, ωy));
    ``error`` e = s − s* (2N,); ``gain`` λ used; ``condition`` of L̂; ``saturation`` the scale
    applied (1 = none); ``direction`` L̂⁺·e before gain, sequencing and saturation (ViSP's
    e1)."""

    values: np.ndarray
    twist: np.ndarray
    error: np.ndarray
    gain: float
    condition: float
    saturation: float
    notes: list[str] = field(default_factory=list)
    direction: np.ndarray = field(default_factory=lambda: np.zeros(0))


def compute_command(
    features: PointFeatures | Sequence[PointFeatures],
    settings: LawSettings,
    sequencing: tuple[np.ndarray, float] | None = None,
) -> CommandResult:
    """V = −λ·L̂⁺·e over the stacked features (the paper's eqs. 5–6), or V = −λ·(W·L̂)⁺·W·e
    when features carry weights (the M-estimator option; W repeats each weight for x and y;
    a feature set without weights counts 1). L̂ (2N, 6) comes from the features at
    ``settings.interaction``; the robot keeps its columns (planar: vx, vz, ωy; camera6: all
    six) and, for the unicycle, L̂·J (2N, 2). The returned ``error`` is the unweighted e (2N,).

    ``sequencing`` = (d0, t): task sequencing, V = −λ·L̂⁺·e + λ·d0·exp(−μ·t) with d0 the
    ``direction`` L̂⁺·e at t = 0 s and μ = ``settings.sequencing_mu``, so that the command
    starts from zero instead of jumping (Mansard and Chaumette, "Task sequencing for
    high-level sensor-based control", IEEE T-RO 2007, eq. 17; ViSP's
    vpServo::computeControlLaw(t))."""
    sets = [features] if isinstance(features, PointFeatures) else list(features)
    e = np.concatenate([f.error() for f in sets])
    columns = CAMERA6_COLUMNS if settings.model == "camera6" else PLANAR3_COLUMNS
    L = np.vstack([f.interaction(settings.interaction) for f in sets])[:, columns]
    J = (
        unicycle_jacobian(settings.camera_offset_m)
        if settings.model == "unicycle"
        else np.eye(len(columns))
    )
    LJ = L @ J
    e_used = e
    if any(f.weights is not None for f in sets):
        w = [f.weights if f.weights is not None else np.ones(len(f)) for f in sets]
        w2 = np.repeat(np.concatenate(w), 2)
        LJ, e_used = LJ * w2[:, None], e * w2
    pinv, cond = damped_pinv(LJ, settings.max_condition)
    e_norm = float(np.linalg.norm(e))
    if settings.gain_mode == "adaptive":
        lam = adaptive_gain(e_norm, settings.gain_zero, settings.gain, settings.gain_slope)
    else:
        lam = settings.gain
    direction = pinv @ e_used
    values = -lam * direction
    if sequencing is not None:
        d0, t_s = sequencing
        if np.shape(d0) != direction.shape:
            raise ValueError(f"sequencing's d0 must be {direction.shape}, got {np.shape(d0)}")
        values = values + lam * np.asarray(d0) * math.exp(-settings.sequencing_mu * t_s)
    notes = [] if cond <= settings.max_condition else [f"damped (condition {cond:.3g})"]
    # Saturate in the camera-twist space so the robot's limits hold, keeping the direction.
    _, scale = saturate(J @ values, np.asarray(settings.limits))
    if scale == 0.0:
        notes.append("non-finite command replaced by zero")
        values = np.zeros_like(values)
    else:
        values = values * scale
    return CommandResult(values, J @ values, e, lam, cond, scale, notes, direction)


class Ibvs:
    """The law V = −λ·L̂⁺·e as a law of a frame's features: it stacks point features only.

    With ``settings.sequencing_mu`` > 0 it sequences the task: the first frame it sees is
    t = 0, and frame k is t = k·``period_s`` (frames since the first, lost ones included:
    the robot's clock, not the image's).
    """

    def __init__(self, settings: LawSettings, period_s: float = 0.1) -> None:
        self.settings = settings
        self.period_s = period_s
        self._d0: np.ndarray | None = None
        self._frames = 0

    def __call__(self, features: Sequence[Feature]) -> CommandResult:
        points = [f for f in features if isinstance(f, PointFeatures)]
        if len(points) != len(features):
            raise TypeError("the IBVS law stacks point features only")
        if self.settings.sequencing_mu <= 0:
            return compute_command(points, self.settings)
        if self._d0 is None:
            first = compute_command(points, self.settings)
            self._d0 = first.direction
        t_s = self._frames * self.period_s
        self._frames += 1
        return compute_command(points, self.settings, (self._d0, t_s))

    def lost(self) -> None:
        """A frame without features: time goes on."""
        if self._d0 is not None:
            self._frames += 1


class ConvergenceMonitor:
    """Converged once, for ``frames`` consecutive frames, the mean feature error stayed below
    ``threshold_px`` and the command below ``twist_fraction`` of the robot's limits (a robot
    held off its goal by a command that compensates an error the image does not show is not
    converged); a lost frame resets the count."""

    def __init__(self, threshold_px: float, frames: int, twist_fraction: float = 1.0) -> None:
        self.threshold_px = threshold_px
        self.frames = frames
        self.twist_fraction = twist_fraction
        self._count = 0

    def reset(self) -> None:
        self._count = 0

    def update(self, mean_px: float | None, twist_fraction: float = 0.0) -> bool:
        """``twist_fraction``: the largest |component| of the command over its limit."""
        small = twist_fraction <= self.twist_fraction
        if mean_px is not None and mean_px < self.threshold_px and small:
            self._count += 1
        else:
            self._count = 0
        return self._count >= self.frames
