"""The control law V = −λ·L̂⁺·e (the paper's eqs. 5–6), its gains, the damped
pseudo-inverse, saturation, depth estimates and the convergence test.

Everything here is a pure function of arrays: points in normalised image coordinates (N, 2),
depths in metres (N,), twists in the current camera frame.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from shared.control.features import Feature, Interaction, PointFeatures
from shared.control.interaction import PLANAR3_COLUMNS
from shared.geometry.kinematics import saturate, unicycle_jacobian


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
    model: Literal["planar3", "unicycle"] = "planar3"
    camera_offset_m: float = 0.0
    limits: tuple[float, float, float] = (0.25, 0.25, 0.6)  # |vx|, |vz| m/s, |ωy| rad/s


@dataclass
class CommandResult:
    """``values``: planar3 (vx, vz, ωy) or unicycle (v, ω) after saturation; ``twist`` the
    camera twist (vx, vz, ωy) they produce; ``error`` e = s − s* (2N,); ``gain`` λ used;
    ``condition`` of L̂; ``saturation`` the scale applied (1 = none)."""

    values: np.ndarray
    twist: np.ndarray
    error: np.ndarray
    gain: float
    condition: float
    saturation: float
    notes: list[str] = field(default_factory=list)


def compute_command(
    features: PointFeatures | Sequence[PointFeatures], settings: LawSettings
) -> CommandResult:
    """V = −λ·L̂⁺·e over the stacked features (the paper's eqs. 5–6), or V = −λ·(W·L̂)⁺·W·e
    when features carry weights (the M-estimator option; W repeats each weight for x and y;
    a feature set without weights counts 1). L̂ (2N, 6) comes from the features at
    ``settings.interaction``; the robot keeps its columns (vx, vz, ωy) and, for the unicycle,
    L̂·J (2N, 2). The returned ``error`` is the unweighted e (2N,)."""
    sets = [features] if isinstance(features, PointFeatures) else list(features)
    e = np.concatenate([f.error() for f in sets])
    L = np.vstack([f.interaction(settings.interaction) for f in sets])[:, PLANAR3_COLUMNS]
    J = unicycle_jacobian(settings.camera_offset_m) if settings.model == "unicycle" else np.eye(3)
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
    values = -lam * (pinv @ e_used)
    notes = [] if cond <= settings.max_condition else [f"damped (condition {cond:.3g})"]
    # Saturate in the camera-twist space so the robot's limits hold, keeping the direction.
    _, scale = saturate(J @ values, np.asarray(settings.limits))
    if scale == 0.0:
        notes.append("non-finite command replaced by zero")
        values = np.zeros_like(values)
    else:
        values = values * scale
    return CommandResult(values, J @ values, e, lam, cond, scale, notes)


@dataclass(frozen=True)
class Ibvs:
    """The law V = −λ·L̂⁺·e as a law of a frame's features: it stacks point features only."""

    settings: LawSettings

    def __call__(self, features: Sequence[Feature]) -> CommandResult:
        points = [f for f in features if isinstance(f, PointFeatures)]
        if len(points) != len(features):
            raise TypeError("the IBVS law stacks point features only")
        return compute_command(points, self.settings)


class ConvergenceMonitor:
    """Converged once the mean feature error stayed below ``threshold_px`` for ``frames``
    consecutive frames ; a lost frame resets the count."""

    def __init__(self, threshold_px: float, frames: int) -> None:
        self.threshold_px = threshold_px
        self.frames = frames
        self._count = 0

    def update(self, mean_px: float | None) -> bool:
        if mean_px is not None and mean_px < self.threshold_px:
            self._count += 1
        else:
            self._count = 0
        return self._count >= self.frames
