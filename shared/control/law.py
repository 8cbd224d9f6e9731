"""The control law V = −λ·L̂⁺·e (the paper's eqs. 5–6; spec ibvs.md), its gains, the damped
pseudo-inverse, saturation, depth estimates and the convergence test.

Everything here is a pure function of arrays: points in normalised image coordinates (N, 2),
depths in metres (N,), twists in the current camera frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Literal

import numpy as np

from shared.control.interaction import planar3_interaction
from shared.geometry.kinematics import saturate, unicycle_jacobian

Interaction = Literal["current", "desired", "mean"]


def adaptive_gain(error_norm: float, gain_zero: float, gain_inf: float, slope: float) -> float:
    """λ(‖e‖) = (λ0 − λ∞)·exp(−λ'0·‖e‖/(λ0 − λ∞)) + λ∞: λ0 at ‖e‖ = 0, λ∞ far away, with
    slope λ'0 at zero (spec ibvs.md, "gain"). Constant λ∞ when λ0 = λ∞."""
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


def plane_depths(xy: np.ndarray, normal: np.ndarray, distance: float) -> np.ndarray:
    """Depth Z of the points where the rays through ``xy`` (N, 2, normalised) meet the plane
    nᵀX = d (camera frame, n unit, d > 0 m): Z = d / (nᵀ·(x, y, 1))."""
    rays = np.column_stack([xy, np.ones(len(xy))])
    denom = rays @ np.asarray(normal, dtype=np.float64)
    with np.errstate(divide="ignore"):
        z = distance / denom
    return np.where(denom > 1e-9, z, np.nan)


def euclidean_homography(H_pixels: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """The Euclidean homography He = K⁻¹·H·K (desired → current normalised coordinates),
    scaled so that its middle singular value is 1 and it maps points in front to points in
    front — then He = R + t·n*ᵀ/d* exactly. None if H is degenerate."""
    if H_pixels is None or not np.all(np.isfinite(H_pixels)):
        return None
    He = np.linalg.inv(K) @ H_pixels @ K
    s = np.linalg.svd(He, compute_uv=False)
    if s[1] <= 1e-12:
        return None
    He = He / s[1]
    if He[2, 2] < 0:  # the desired optical axis point must map in front of the camera
        He = -He
    return He


def depths_from_homography(
    He: np.ndarray, xy_desired: np.ndarray, z_desired: np.ndarray
) -> np.ndarray:
    """Current depths of planar points from the Euclidean homography.

    A point on the plane is X* = Z*·(x*, y*, 1) in the desired frame and X = R·X* + t =
    He·X* in the current one (since n*ᵀX* = d*), so Z = Z*·(He·(x*, y*, 1))₃."""
    rays = np.column_stack([xy_desired, np.ones(len(xy_desired))])
    return z_desired * (rays @ He[2])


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


HUBER_K = 1.345  # the usual 95 %-efficiency tuning constants, in units of the robust scale
TUKEY_C = 4.685
MIN_SCALE_PX = 0.5  # the robust scale never goes below half a pixel (noise floor)


def m_estimator_weights(residual_px: np.ndarray, kind: str) -> np.ndarray:
    """Weights (N,) in [0, 1] of features with transfer residuals ``residual_px`` (N,) ≥ 0:
    scale σ = max(1.4826 · median residual, ``MIN_SCALE_PX``); Huber w = min(1, kσ/r),
    Tukey w = (1 − (r/cσ)²)² for r < cσ, else 0 (spec ibvs.md, "which features enter e")."""
    r = np.abs(np.asarray(residual_px, dtype=np.float64))
    if kind == "none" or len(r) == 0:
        return np.ones(len(r))
    sigma = max(1.4826 * float(np.median(r)), MIN_SCALE_PX)
    if kind == "huber":
        with np.errstate(divide="ignore"):
            return np.where(r <= HUBER_K * sigma, 1.0, HUBER_K * sigma / np.maximum(r, 1e-12))
    if kind == "tukey":
        u = r / (TUKEY_C * sigma)
        return np.where(u < 1.0, (1.0 - u**2) ** 2, 0.0)
    raise ValueError(f"unknown weighting {kind!r} (none, huber, tukey)")


def compute_command(
    s: np.ndarray,
    s_star: np.ndarray,
    z: np.ndarray,
    z_star: np.ndarray,
    settings: LawSettings,
    weights: np.ndarray | None = None,
) -> CommandResult:
    """V = −λ·L̂⁺·e for N matched points (eqs. 5–6), or V = −λ·(W·L̂)⁺·W·e with per-feature
    ``weights`` (N,) (the M-estimator option; W repeats each weight for x and y).

    ``s``, ``s_star``: (N, 2) current and desired normalised coordinates; ``z``, ``z_star``:
    (N,) current and desired depths (m). L̂ is the planar interaction matrix (2N, 3) at the
    current points, the desired points, or their mean; for the unicycle it is L̂·J (2N, 2).
    The returned ``error`` is the unweighted e.
    """
    s = np.asarray(s, dtype=np.float64)
    s_star = np.asarray(s_star, dtype=np.float64)
    if s.shape != s_star.shape or s.ndim != 2 or s.shape[1] != 2:
        raise ValueError(f"s and s* must be (N, 2) of the same shape: {s.shape}, {s_star.shape}")
    e = (s - s_star).reshape(-1)
    if settings.interaction == "current":
        L = planar3_interaction(s, z)
    elif settings.interaction == "desired":
        L = planar3_interaction(s_star, z_star)
    else:
        L = 0.5 * (planar3_interaction(s, z) + planar3_interaction(s_star, z_star))
    J = unicycle_jacobian(settings.camera_offset_m) if settings.model == "unicycle" else np.eye(3)
    LJ = L @ J
    e_used = e
    if weights is not None:
        w2 = np.repeat(np.asarray(weights, dtype=np.float64), 2)
        if w2.shape != e.shape or not np.all(np.isfinite(w2)) or np.any(w2 < 0):
            raise ValueError(f"weights must be (N,) finite and ≥ 0, got {np.shape(weights)}")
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


class ConvergenceMonitor:
    """Converged once the mean feature error stayed below ``threshold_px`` for ``frames``
    consecutive frames (spec ibvs.md, "Convergence"); a lost frame resets the count."""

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
