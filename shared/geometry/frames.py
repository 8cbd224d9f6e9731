"""Rigid transforms between a robot's frames, and the change of frame of a twist.

Frames follow REP-103 where they meet ROS: a robot base is x forward, y left, z up; a camera
optical frame is x right, y down, z forward. ``Frame`` (R, p) is the pose of a child frame in
a parent frame: a point q of the child is R·q + p in the parent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import numpy.typing as npt


def rotation_rpy(roll: float, pitch: float, yaw: float) -> np.ndarray:
    """(3, 3) rotation of fixed-axis roll, pitch, yaw (rad): R = Rz(yaw)·Ry(pitch)·Rx(roll),
    as URDF joints and tf2 write it."""
    cr, sr, cp, sp = math.cos(roll), math.sin(roll), math.cos(pitch), math.sin(pitch)
    cy, sy = math.cos(yaw), math.sin(yaw)
    return np.array(
        [
            [cy * cp, cy * sp * sr - sy * cr, cy * sp * cr + sy * sr],
            [sy * cp, sy * sp * sr + cy * cr, sy * sp * cr - cy * sr],
            [-sp, cp * sr, cp * cr],
        ]
    )


@dataclass(frozen=True)
class Frame:
    """The pose of a child frame in its parent: ``rotation`` (3, 3), ``translation`` (3,) m."""

    rotation: np.ndarray
    translation: np.ndarray

    @classmethod
    def from_xyz_rpy(cls, xyz: tuple[float, ...], rpy: tuple[float, ...]) -> Frame:
        return cls(rotation_rpy(*rpy), np.asarray(xyz, dtype=np.float64).reshape(3))

    def twist_to_parent(self, v: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """A rigid body's twist, given at the child's origin in child axes — linear ``v``
        (3,) m/s and angular ``w`` (3,) rad/s — as the same body's twist at the parent's
        origin in parent axes: w' = R·w, v' = R·v + p × w' (the adjoint map)."""
        w_p = self.rotation @ np.asarray(w, dtype=np.float64).reshape(3)
        v_p = self.rotation @ np.asarray(v, dtype=np.float64).reshape(3)
        return v_p + np.cross(self.translation, w_p), w_p

    def twist_from_parent(self, v: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The inverse of ``twist_to_parent``."""
        w_p = np.asarray(w, dtype=np.float64).reshape(3)
        v_p = np.asarray(v, dtype=np.float64).reshape(3) - np.cross(self.translation, w_p)
        return self.rotation.T @ v_p, self.rotation.T @ w_p


def thetau_rotation(thetau: npt.ArrayLike) -> np.ndarray:
    """(3, 3) rotation of the rotation vector θu (3,) in rad (Rodrigues' formula; ViSP's
    vpThetaUVector)."""
    r = np.asarray(thetau, dtype=np.float64).reshape(3)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return np.eye(3)
    k = r / angle
    K = np.array([[0.0, -k[2], k[1]], [k[2], 0.0, -k[0]], [-k[1], k[0], 0.0]])
    return np.eye(3) + math.sin(angle) * K + (1 - math.cos(angle)) * (K @ K)


def rotation_thetau(R: np.ndarray) -> np.ndarray:
    """θu (3,) in rad of a rotation (3, 3), the angle in [0, π]; the inverse of
    ``thetau_rotation``."""
    R = np.asarray(R, dtype=np.float64)
    c = max(-1.0, min(1.0, (float(np.trace(R)) - 1) / 2))
    angle = math.acos(c)
    axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
    if angle < 1e-9:
        return 0.5 * axis  # first order: R ≈ I + [θu]×
    if math.pi - angle < 1e-6:  # near π the antisymmetric part vanishes: from R + I
        B = (R + np.eye(3)) / 2
        k = B[:, int(np.argmax(np.diag(B)))]
        return angle * k / np.linalg.norm(k)
    return angle * axis / (2 * math.sin(angle))


def homogeneous(rotation: npt.ArrayLike, translation: npt.ArrayLike) -> np.ndarray:
    """The (4, 4) transform aTb of b's rotation (3, 3) and origin (3,) in a."""
    T = np.eye(4)
    T[:3, :3] = rotation
    T[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return T


def target_frame(camera: np.ndarray, distance_m: float) -> np.ndarray:
    """aTo (4, 4) of the target frame o: the desired camera's ``camera`` (aTcd, (4, 4)) moved
    ``distance_m`` along its optical axis, so that cdMo = (0, 0, distance_m, 0, 0, 0)."""
    return np.asarray(camera, dtype=np.float64) @ homogeneous(np.eye(3), [0.0, 0.0, distance_m])


def pose_vector(T: np.ndarray) -> np.ndarray:
    """(tx, ty, tz, θux, θuy, θuz) (6,), m and rad, of a (4, 4) transform (ViSP's
    vpPoseVector)."""
    T = np.asarray(T, dtype=np.float64)
    return np.concatenate([T[:3, 3], rotation_thetau(T[:3, :3])])


def planar_pose_rep103(pose: np.ndarray) -> tuple[float, float, float]:
    """A ground-plane pose (x_m right, z_m forward, θ about the downward y, positive turning
    right; see ``kinematics``) as REP-103 (x forward, y left, yaw about z up): (z, −x, −θ)."""
    x, z, theta = (float(v) for v in np.asarray(pose).reshape(3))
    return z, -x, -theta


def thetau_quaternion(thetau: npt.ArrayLike) -> tuple[float, float, float, float]:
    """The unit quaternion (x, y, z, w) of the rotation vector θu (3,) in rad."""
    r = np.asarray(thetau, dtype=np.float64).reshape(3)
    angle = float(np.linalg.norm(r))
    if angle < 1e-12:
        return 0.0, 0.0, 0.0, 1.0
    x, y, z = (r / angle * math.sin(angle / 2)).tolist()
    return x, y, z, math.cos(angle / 2)


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` rad about z."""
    return 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)
