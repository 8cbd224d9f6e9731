"""Planar robot kinematics in the ground frame of the desired pose: the camera twist a command
produces, its saturation, and its exact integration.

Ground frame g: origin at the desired camera position, x right, y down, z forward (the desired
camera's axes). A pose is (x_m, z_m, theta_rad): the camera's position on the ground plane and
its heading about y (positive turns the optical axis toward +x). The camera's axes in g are
x_c = (cos θ, −sin θ) and z_c = (sin θ, cos θ) in (x, z) components.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from typing import ClassVar

import numpy as np

from vservo.shared.geometry.frames import thetau_rotation


def integrate_planar(pose: np.ndarray, twist: np.ndarray, dt: float) -> np.ndarray:
    """Exact pose after holding the camera twist (vx, vz, ωy) — camera frame, m/s and rad/s —
    for ``dt`` seconds (the SE(2) exponential). ``pose``, result: (3,) (x_m, z_m, theta_rad)."""
    x, z, th = (float(v) for v in pose)
    vx, vz, w = (float(v) for v in twist)
    phi = w * dt
    if abs(phi) < 1e-9:  # straight line: the limit of the expressions below
        s, c = math.sin(th), math.cos(th)
        dx, dz = (vx * c + vz * s) * dt, (-vx * s + vz * c) * dt
    else:
        s0, c0, s1, c1 = math.sin(th), math.cos(th), math.sin(th + phi), math.cos(th + phi)
        # ∫ R(θ0 + ωt) dt over [0, dt], R mapping camera (vx, vz) to ground (ẋ, ż).
        dx = ((s1 - s0) * vx + (c0 - c1) * vz) / w
        dz = ((c1 - c0) * vx + (s1 - s0) * vz) / w
    return np.array([x + dx, z + dz, th + phi])


def camera_twist(model: str, values: np.ndarray, camera_offset_m: float) -> np.ndarray:
    """The camera twist (vx, vz, ωy) produced by a command of ``model`` (planar3: itself;
    unicycle: J·(v, ω), see ``unicycle_jacobian``)."""
    values = np.asarray(values, dtype=np.float64)
    if model == "planar3":
        return values.copy()
    if model == "unicycle":
        return unicycle_jacobian(camera_offset_m) @ values
    raise ValueError(f"unknown robot model {model!r}")


def ground_to_camera(points_g: np.ndarray, pose: np.ndarray) -> np.ndarray:
    """Points (N, 3) in the ground frame (x, y down, z) — the desired camera's — expressed in
    the camera frame of ``pose``: a planar (x_m, z_m, theta_rad) (the camera at height y = 0
    of the ground frame) or an arm's (6,) cdMc (t m, θu rad): X_c = Rᵀ·(X − t)."""
    if len(pose) == 6:
        R = thetau_rotation(pose[3:])
        return (np.asarray(points_g, dtype=np.float64) - np.asarray(pose[:3])) @ R
    x, z, th = (float(v) for v in pose)
    c, s = math.cos(th), math.sin(th)
    d = np.asarray(points_g, dtype=np.float64) - np.array([x, 0.0, z])
    return np.column_stack([c * d[:, 0] - s * d[:, 2], d[:, 1], s * d[:, 0] + c * d[:, 2]])


def camera_position(poses: np.ndarray) -> np.ndarray:
    """The camera positions (N, 3) in the desired camera's frame of planar poses (N, 3) or an
    arm's (N, 6)."""
    p = np.atleast_2d(np.asarray(poses, dtype=np.float64))
    if p.shape[1] == 6:
        return p[:, :3]
    return np.column_stack([p[:, 0], np.zeros(len(p)), p[:, 1]])


def path_length(poses: np.ndarray) -> float:
    """Length (m) of the polyline through the camera positions of ``poses`` (N, 3) or (N, 6)."""
    if len(poses) < 2:
        return 0.0
    return float(np.linalg.norm(np.diff(camera_position(poses), axis=0), axis=1).sum())


def _median_magnitudes(
    columns: tuple[str, ...], errors: Sequence[PoseError]
) -> dict[str, float | None]:
    """The median of |value| of each of ``columns`` over ``errors`` (None when empty)."""
    cells = [e.cells() for e in errors]
    return {c: float(np.median([abs(x[c]) for x in cells])) if cells else None for c in columns}


@dataclass(frozen=True)
class PlanarPoseError:
    """A planar robot's pose error with respect to the desired pose (zero): ΔTx, ΔTz (m) and
    Δθy (rad) in the ground frame g."""

    x_m: float
    z_m: float
    theta_rad: float

    NAMES: ClassVar[tuple[str, ...]] = ("x_m", "z_m", "theta_rad")  # a pose's (3,) components
    COLUMNS: ClassVar[tuple[str, ...]] = ("x_cm", "z_cm", "theta_rad")

    @classmethod
    def of(cls, pose: np.ndarray) -> PlanarPoseError:
        """From a pose (3,) (x_m, z_m, theta_rad)."""
        return cls(*(float(v) for v in pose))

    def cells(self) -> dict[str, float]:
        """The error in the units tables show it: ΔTx, ΔTz in cm, Δθy in rad (signed)."""
        return {"x_cm": self.x_m * 100.0, "z_cm": self.z_m * 100.0, "theta_rad": self.theta_rad}

    def text(self) -> str:
        """As the run's summary prints it."""
        x, z = self.x_m * 100, self.z_m * 100
        return f"x {x:+.2f} cm   z {z:+.2f} cm   θ {self.theta_rad:+.4f} rad"

    @classmethod
    def medians(cls, errors: Sequence[PoseError]) -> dict[str, float | None]:
        """Median |ΔTx|, |ΔTz| (cm) and |Δθy| (rad) over ``errors`` (planar robots')."""
        return _median_magnitudes(cls.COLUMNS, errors)


@dataclass(frozen=True)
class ArmPoseError:
    """An arm's pose error: the current camera in the desired one, cdMc, as t (m) and θu (rad),
    with the translation's length (m) and the rotation's angle (rad)."""

    tx_m: float
    ty_m: float
    tz_m: float
    tux_rad: float
    tuy_rad: float
    tuz_rad: float
    translation_m: float
    rotation_rad: float

    NAMES: ClassVar[tuple[str, ...]] = ("tx_m", "ty_m", "tz_m", "tux_rad", "tuy_rad", "tuz_rad")
    COLUMNS: ClassVar[tuple[str, ...]] = ("translation_mm", "rotation_deg")

    @classmethod
    def of(cls, pose: np.ndarray) -> ArmPoseError:
        """From cdMc as a pose vector (6,) (t m, θu rad)."""
        p = np.asarray(pose, dtype=np.float64)
        tx, ty, tz, ux, uy, uz = (float(v) for v in p)
        t, r = float(np.linalg.norm(p[:3])), float(np.linalg.norm(p[3:]))
        return cls(tx, ty, tz, ux, uy, uz, translation_m=t, rotation_rad=r)

    def cells(self) -> dict[str, float]:
        """The error in the units tables show it: |t| in mm, |θu| in degrees."""
        return {
            "translation_mm": self.translation_m * 1e3,
            "rotation_deg": math.degrees(self.rotation_rad),
        }

    def text(self) -> str:
        """As the run's summary prints it: length and components (mm), angle and θu (°)."""
        t = "  ".join(f"{v * 1e3:+.2f}" for v in (self.tx_m, self.ty_m, self.tz_m))
        r = "  ".join(f"{math.degrees(v):+.3f}" for v in (self.tux_rad, self.tuy_rad, self.tuz_rad))
        return (
            f"{self.translation_m * 1e3:.2f} mm ({t})   "
            f"{math.degrees(self.rotation_rad):.3f}° (θu {r})"
        )

    @classmethod
    def medians(cls, errors: Sequence[PoseError]) -> dict[str, float | None]:
        """Median translation length (mm) and rotation angle (deg) over ``errors`` (an
        arm's)."""
        return _median_magnitudes(cls.COLUMNS, errors)


PoseError = PlanarPoseError | ArmPoseError
# The pose error of a pose by its size: (3,) a planar robot's, (6,) an arm's.
POSE_ERRORS: dict[int, type[PlanarPoseError] | type[ArmPoseError]] = {
    len(PlanarPoseError.NAMES): PlanarPoseError,
    len(ArmPoseError.NAMES): ArmPoseError,
}


def pose_error(pose: np.ndarray) -> PoseError:
    """Pose error with respect to the desired pose (zero) of a planar pose (3,) or an arm's
    (6,) cdMc."""
    return POSE_ERRORS[len(pose)].of(pose)


def unicycle_jacobian(camera_offset_m: float) -> np.ndarray:
    """(3, 2) map from unicycle inputs (v, ω) to the planar camera twist (vx, vz, ωy).

    The camera sits ``camera_offset_m`` = l ahead of the wheel axis on the robot's forward
    axis (the camera's z). Turning at ω about the axis (the camera's y, down) moves the camera
    origin by ω × (0, 0, l) = (ω·l, 0, 0): vx = l·ω, vz = v, ωy = ω.
    """
    return np.array([[0.0, camera_offset_m], [1.0, 0.0], [0.0, 1.0]])


def saturate(twist: np.ndarray, limits: np.ndarray) -> tuple[np.ndarray, float]:
    """Scale the whole twist so no component exceeds its limit (keeps its direction);
    return it and the scale applied (1.0 when within limits). Non-finite input gives zeros."""
    twist = np.asarray(twist, dtype=np.float64)
    if not np.all(np.isfinite(twist)):
        return np.zeros_like(twist), 0.0
    ratio = float(np.max(np.abs(twist) / limits)) if twist.size else 0.0
    if ratio <= 1.0:
        return twist, 1.0
    return twist / ratio, 1.0 / ratio


def base_pose(pose: np.ndarray, forward_m: float, left_m: float) -> np.ndarray:
    """The ground pose (x_m, z_m, theta_rad) of a robot's base from its camera's ``pose``
    (3,), both in the ground frame of the base at its goal (the base's axes: x right, z
    forward). The camera sits ``forward_m`` ahead of the base origin and ``left_m`` to its
    left (base_link → camera, REP-103's x and y), looking forward: camera = base +
    forward·(sin θ, cos θ) − left·(cos θ, −sin θ); at the goal the base is at
    (left, −forward) of the goal camera."""
    x, z, th = (float(v) for v in pose)
    s, c = math.sin(th), math.cos(th)
    xb, zb = x - forward_m * s + left_m * c, z - forward_m * c - left_m * s
    return np.array([xb - left_m, zb + forward_m, th])
