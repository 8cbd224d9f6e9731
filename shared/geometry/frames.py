"""Rigid transforms between a robot's frames, and the change of frame of a twist.

Frames follow REP-103 where they meet ROS: a robot base is x forward, y left, z up; a camera
optical frame is x right, y down, z forward. ``Frame`` (R, p) is the pose of a child frame in
a parent frame: a point q of the child is R·q + p in the parent.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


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


def planar_pose_rep103(pose: np.ndarray) -> tuple[float, float, float]:
    """A ground-plane pose (x_m right, z_m forward, θ about the downward y, positive turning
    right; see ``kinematics``) as REP-103 (x forward, y left, yaw about z up): (z, −x, −θ)."""
    x, z, theta = (float(v) for v in np.asarray(pose).reshape(3))
    return z, -x, -theta


def yaw_quaternion(yaw: float) -> tuple[float, float, float, float]:
    """(x, y, z, w) of a rotation by ``yaw`` rad about z."""
    return 0.0, 0.0, math.sin(yaw / 2), math.cos(yaw / 2)
