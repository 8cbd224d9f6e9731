"""Visual features: each builds its value s, its desired value s*, its error e = s − s* and its
interaction matrix L (ṡ = L·V); the law only stacks them (as ViSP's vpFeaturePoint and vpServo
split the work: Marchand, Spindler and Chaumette, "ViSP for visual servoing", IEEE RAM 2005).

A feature source turns one frame's matches into a tuple of features: ``InlierMatches`` takes
every inlier match, the desired keypoint against its current match (the paper, Section 4),
with optional M-estimator weights; ``TransferredGrid`` takes a fixed grid on the target in the
desired image and its transfer through the estimated homography. Both take depths from the
target plane (Z*) and, with ``depth = "homography"``, the current ones from the Euclidean
homography (Malis and Chaumette, "2 1/2 D visual servoing", IEEE T-RA 1999).
``HomographyPose`` adds to the transferred grid the camera's planar pose decomposed from the
homography (``PlanarPose``), the feature of the unicycle law (``shared.control.unicycle``).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np

from vservo.shared.control.interaction import point_interaction
from vservo.shared.geometry.camera import normalise
from vservo.shared.geometry.homography import (
    depths_from_homography,
    euclidean_homography,
    planar_pose,
    plane_depths,
    transfer,
)

Interaction = Literal["current", "desired", "mean"]
# The target plane in the desired camera frame: n*ᵀX = d*, n* along the optical axis.
DESIRED_NORMAL = np.array([0.0, 0.0, 1.0])


HUBER_K = 1.345  # the usual 95 %-efficiency tuning constants, in units of the robust scale
TUKEY_C = 4.685
MIN_SCALE_PX = 0.5  # the robust scale never goes below half a pixel (noise floor)


def m_estimator_weights(residual_px: np.ndarray, kind: str) -> np.ndarray:
    """Weights (N,) in [0, 1] of features with transfer residuals ``residual_px`` (N,) ≥ 0:
    scale σ = max(1.4826 · median residual, ``MIN_SCALE_PX``); Huber w = min(1, kσ/r),
    Tukey w = (1 − (r/cσ)²)² for r < cσ, else 0 (Comport, Marchand and Chaumette, "Statistically
    robust 2-D visual servoing", IEEE T-RO 2006)."""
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


@dataclass(frozen=True)
class PointFeatures:
    """N image points as features. ``s``, ``s_star``: (N, 2) current and desired normalised
    coordinates (camera frame: x right, y down); ``z``, ``z_star``: (N,) depths in metres;
    ``weights``: (N,) in [0, 1] or None; ``px``, ``px_star``: (N, 2) the same points in
    pixels, for the error in pixels. Shapes are checked here."""

    s: np.ndarray
    s_star: np.ndarray
    z: np.ndarray
    z_star: np.ndarray
    weights: np.ndarray | None = None
    px: np.ndarray | None = None
    px_star: np.ndarray | None = None

    def __post_init__(self) -> None:
        s, s_star = np.asarray(self.s, np.float64), np.asarray(self.s_star, np.float64)
        if s.shape != s_star.shape or s.ndim != 2 or s.shape[1] != 2:
            raise ValueError(
                f"s and s* must be (N, 2) of the same shape: {s.shape}, {s_star.shape}"
            )
        object.__setattr__(self, "s", s)
        object.__setattr__(self, "s_star", s_star)
        if self.weights is not None:
            w = np.asarray(self.weights, dtype=np.float64)
            if w.shape != (len(s),) or not np.all(np.isfinite(w)) or np.any(w < 0):
                raise ValueError(f"weights must be (N,) finite and ≥ 0, got {np.shape(w)}")
            object.__setattr__(self, "weights", w)

    def __len__(self) -> int:
        return len(self.s)

    def error(self) -> np.ndarray:
        """e = s − s*, (2N,): x₀, y₀, x₁, y₁, …"""
        return (self.s - self.s_star).reshape(-1)

    def interaction(self, at: Interaction) -> np.ndarray:
        """L̂ (2N, 6) at the current points, the desired ones, or their mean (the paper's
        eq. 7; the mean is Malis' choice, "Improving vision-based control using efficient
        second-order minimization techniques", ICRA 2004)."""
        if at == "current":
            return point_interaction(self.s, self.z)
        if at == "desired":
            return point_interaction(self.s_star, self.z_star)
        current = point_interaction(self.s, self.z)
        return 0.5 * (current + point_interaction(self.s_star, self.z_star))

    def pixel_errors(self) -> np.ndarray:
        """Distances (N,) in pixels between current and desired points."""
        if self.px is None or self.px_star is None:
            raise ValueError("these features carry no pixel coordinates")
        return np.linalg.norm(self.px - self.px_star, axis=1)


@dataclass(frozen=True)
class PlanarPose:
    """The camera's planar pose as a feature: s = (x_m, z_m, theta_rad), the current camera in
    the desired camera's ground frame (``shared.geometry.kinematics``), s* = 0, e = s. Its
    interaction matrix (3, 3) maps the camera twist (vx, vz, ωy) to ṡ: the ground velocity
    is the camera's rotated by θ, and θ̇ = ωy (a position-based feature, as ViSP's
    vpFeatureTranslation and vpFeatureThetaU are in 3D)."""

    pose: np.ndarray

    def __post_init__(self) -> None:
        pose = np.asarray(self.pose, dtype=np.float64)
        if pose.shape != (3,) or not np.all(np.isfinite(pose)):
            raise ValueError(f"a planar pose must be (3,) finite, got {pose.shape}")
        object.__setattr__(self, "pose", pose)

    def error(self) -> np.ndarray:
        """e = s − s* = s, (3,): m, m, rad."""
        return self.pose.copy()

    def interaction(self) -> np.ndarray:
        """L (3, 3), ṡ = L·(vx, vz, ωy)."""
        c, s = np.cos(self.pose[2]), np.sin(self.pose[2])
        return np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])


Feature = PointFeatures | PlanarPose


@dataclass(frozen=True)
class Lost:
    """No features this frame, and why."""

    reason: str


@dataclass(frozen=True)
class Camera:
    """What a source needs to turn pixels into features: K (3, 3), the target plane's
    distance d* (m) from the desired camera, and the depth model."""

    K: np.ndarray
    distance_m: float
    depth: Literal["desired", "homography"] = "desired"

    def features(
        self,
        px_star: np.ndarray,
        px: np.ndarray,
        H: np.ndarray,
        weights: np.ndarray | None = None,
    ) -> PointFeatures | Lost:
        """Point features of desired/current pixels (N, 2) under the pixel homography H."""
        s_star, s = normalise(px_star, self.K), normalise(px, self.K)
        z_star = plane_depths(s_star, DESIRED_NORMAL, self.distance_m)
        z = z_star
        if self.depth == "homography":
            He = euclidean_homography(H, self.K)
            if He is None:
                return Lost("degenerate homography")
            z = depths_from_homography(He, s_star, z_star)
        if not (np.all(np.isfinite(z)) and np.all(z > 0)):
            return Lost("a feature's depth is not positive")
        return PointFeatures(s, s_star, z, z_star, weights, px=px, px_star=px_star)


@dataclass(frozen=True)
class InlierMatches:
    """Every inlier match as a point feature (the paper's choice), weighted by an
    M-estimator of its transfer residual unless ``weighting`` is ``none``."""

    camera: Camera
    weighting: str = "none"

    def __call__(
        self, desired_xy: np.ndarray, current_xy: np.ndarray, inlier: np.ndarray, H: np.ndarray
    ) -> tuple[Feature, ...] | Lost:
        des = np.asarray(desired_xy, np.float64)[inlier]
        cur = np.asarray(current_xy, np.float64)[inlier]
        weights = None
        if self.weighting != "none":
            residual = np.linalg.norm(transfer(H, des) - cur, axis=1)
            weights = m_estimator_weights(residual, self.weighting)
        features = self.camera.features(des, cur, H, weights)
        return features if isinstance(features, Lost) else (features,)


@dataclass(frozen=True)
class TransferredGrid:
    """A fixed grid ``grid_xy`` (M, 2) of desired pixels and its transfer through H: M
    features whatever the matches, as smooth as the homography."""

    camera: Camera
    grid_xy: np.ndarray

    def __call__(
        self, desired_xy: np.ndarray, current_xy: np.ndarray, inlier: np.ndarray, H: np.ndarray
    ) -> tuple[Feature, ...] | Lost:
        cur = transfer(H, self.grid_xy)
        if not np.all(np.isfinite(cur)):
            return Lost("the homography sends the target to infinity")
        features = self.camera.features(self.grid_xy, cur, H)
        return features if isinstance(features, Lost) else (features,)


@dataclass(frozen=True)
class HomographyPose:
    """The transferred grid (for the image error and the convergence test) and the current
    camera's ``PlanarPose``, decomposed from the homography with the target's known normal
    and distance (``shared.geometry.homography.planar_pose``)."""

    grid: TransferredGrid

    def __call__(
        self, desired_xy: np.ndarray, current_xy: np.ndarray, inlier: np.ndarray, H: np.ndarray
    ) -> tuple[Feature, ...] | Lost:
        points = self.grid(desired_xy, current_xy, inlier, H)
        if isinstance(points, Lost):
            return points
        camera = self.grid.camera
        He = euclidean_homography(H, camera.K)
        pose = None if He is None else planar_pose(He, camera.distance_m)
        if pose is None:
            return Lost("the homography is not a planar motion's")
        return (*points, PlanarPose(pose))
