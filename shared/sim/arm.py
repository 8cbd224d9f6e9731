"""A 7-joint arm with a camera on its flange, commanded as a real arm driver is commanded: with
the camera's twist. The arm is the Franka Emika Panda of pybullet_data
(``franka_panda/panda.urdf``, its joint position and velocity limits).

Frames: the base b is pybullet's world (z up); the flange e is ``panda_link8`` (Franka's flange
frame); the camera c is fixed on it at ``eMc`` (4, 4), OpenCV axes (x right, y down, z forward).
A camera twist v_c = (vx, vy, vz, ωx, ωy, ωz) is in the current camera frame (m/s, rad/s), as
the IBVS law gives it (ViSP's EYEINHAND_CAMERA). Joint positions q (7,) in rad, velocities q̇
(7,) in rad/s.

The twist becomes joint velocities through the flange's geometric Jacobian (pybullet's
``calculateJacobian``, base frame, at the flange origin) and the camera's velocity twist
transformation (ViSP's vpVelocityTwistMatrix): ω_b = R_bc·ω_c,
v_e = R_bc·v_c + ω_b × (p_e − p_c). The inverse is damped least squares,
q̇ = Jᵀ(J·Jᵀ + λ²·I)⁻¹·ẋ, with λ² = λ_max²·(1 − w/w₀)² when the manipulability
w = √det(J·Jᵀ) falls below w₀ (Nakamura and Hanafusa, "Inverse kinematic solutions with
singularity robustness for robot manipulator control", 1986), so the arm slows down near a
singularity instead of whipping its joints. Then the limits hold, in this order:
a joint that would leave its position range within the step is taken out of the solution
(its column of J is dropped and the rest solved again, as a clamping loop does), and all joint
velocities are scaled together to their velocity limits, which keeps the motion's direction.
"""

from __future__ import annotations

import contextlib
import math
from dataclasses import dataclass

import numpy as np
import pybullet

from vservo.shared.config import RobotConfig
from vservo.shared.geometry.frames import (
    Frame,
    homogeneous,
    pose_vector,
    rotation_rpy,
    target_frame,
    thetau_rotation,
)
from vservo.shared.sim.urdf import ARM_JOINTS, arm_joints, urdf_path

FLANGE_LINK = 7  # panda_link8
# A ready pose of Franka's own examples: elbow up, flange pointing down (rad).
READY_Q = (0.0, -math.pi / 4, 0.0, -3 * math.pi / 4, 0.0, math.pi / 2, math.pi / 4)
# The goal camera of the simulated arm's scenarios (base frame): 0.4 m ahead of the base and
# 0.35 m up, looking straight down (the target lies below it, as on a table under a mounted
# arm); image right along the base's −y, image down toward the base. The arm stays above the
# camera, out of its view.
GOAL_CAMERA = np.array(
    [[0.0, -1.0, 0.0, 0.4], [-1.0, 0.0, 0.0, 0.0], [0.0, 0.0, -1.0, 0.35], [0.0, 0.0, 0.0, 1.0]]
)
LIMIT_MARGIN_RAD = 0.02  # joints stop this far inside their position limits
W0 = 0.02  # manipulability below which damping starts
LAMBDA_MAX = 0.05  # the damping at a singularity


def flange_camera(robot: RobotConfig) -> np.ndarray:
    """eMc (4, 4): the camera on the flange, from ``camera_xyz_m`` and ``camera_rpy_rad``."""
    return homogeneous(rotation_rpy(*robot.camera_rpy_rad), robot.camera_xyz_m)


def camera_start(wTcd: np.ndarray, distance_m: float, cMo: tuple[float, ...]) -> np.ndarray:
    """wTc (4, 4) of the start camera: the target frame o is the desired camera ``wTcd``
    (4, 4) moved ``distance_m`` along its optical axis, and ``cMo`` (tx, ty, tz m, θu deg) is
    o in the start camera (``shared.config.PoseConfig``); empty: the goal."""
    if not cMo:
        return wTcd.copy()
    wTo = target_frame(wTcd, distance_m)
    cTo = homogeneous(thetau_rotation(np.radians(cMo[3:])), cMo[:3])
    return wTo @ np.linalg.inv(cTo)


def arm_at_goal(robot: RobotConfig, client: int | None = None) -> Arm:
    """The arm of ``robot`` (its camera on the flange) in ``client`` (or a pybullet client of
    its own), its camera at ``GOAL_CAMERA``."""
    arm = Arm(flange_camera(robot), client=client)
    arm.reach(GOAL_CAMERA)
    return arm


def damped_least_squares(J: np.ndarray, xdot: np.ndarray) -> tuple[np.ndarray, float]:
    """q̇ (n,) = Jᵀ(J·Jᵀ + λ²·I)⁻¹·ẋ for J (6, n) and ẋ (6,), and the manipulability
    w = √det(J·Jᵀ) that sets λ (0 when n < 6)."""
    JJt = J @ J.T
    w = math.sqrt(max(float(np.linalg.det(JJt)), 0.0)) if J.shape[1] >= 6 else 0.0
    lam2 = LAMBDA_MAX**2 * (1.0 - w / W0) ** 2 if w < W0 else 0.0
    return J.T @ np.linalg.solve(JJt + lam2 * np.eye(6), xdot), w


class Arm:
    """The arm in a pybullet client (the scene's, so that it renders; or one of its own).
    ``q`` (7,) is its joint state; ``eMc`` (4, 4) the camera on the flange."""

    def __init__(
        self, eMc: np.ndarray, q: np.ndarray | None = None, client: int | None = None
    ) -> None:
        eMc = np.asarray(eMc, dtype=np.float64)
        if eMc.shape != (4, 4):
            raise ValueError(f"eMc must be (4, 4), got {eMc.shape}")
        self.eMc = eMc
        self._own = client is None
        self._client = pybullet.connect(pybullet.DIRECT) if client is None else client
        self.body = pybullet.loadURDF(urdf_path(), useFixedBase=True, physicsClientId=self._client)
        self.limits = arm_joints()[1]
        # Every movable joint (the fingers too) enters calculateJacobian.
        self._movable = [
            j
            for j in range(pybullet.getNumJoints(self.body, self._client))
            if pybullet.getJointInfo(self.body, j, self._client)[2] != pybullet.JOINT_FIXED
        ]
        self.q = np.zeros(ARM_JOINTS)
        self.set_q(np.asarray(READY_Q if q is None else q, dtype=np.float64))

    def close(self) -> None:
        if self._own:
            with contextlib.suppress(pybullet.error):
                pybullet.disconnect(self._client)

    def __enter__(self) -> Arm:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def set_q(self, q: np.ndarray) -> None:
        q = np.asarray(q, dtype=np.float64)
        if q.shape != (ARM_JOINTS,) or not np.all(np.isfinite(q)):
            raise ValueError(f"joint positions must be ({ARM_JOINTS},) finite, got {q.shape}")
        if np.any(q < self.limits.lower) or np.any(q > self.limits.upper):
            raise ValueError("joint positions outside the arm's limits")
        self.q = q.copy()
        for j, qj in enumerate(q):
            pybullet.resetJointState(self.body, j, float(qj), physicsClientId=self._client)

    def flange_pose(self) -> np.ndarray:
        """bTe (4, 4)."""
        state = pybullet.getLinkState(
            self.body, FLANGE_LINK, computeForwardKinematics=True, physicsClientId=self._client
        )
        T = np.eye(4)
        T[:3, :3] = np.array(pybullet.getMatrixFromQuaternion(state[5])).reshape(3, 3)
        T[:3, 3] = state[4]
        return T

    def skeleton(self) -> np.ndarray:
        """(10, 3) points of the arm in its base frame (m): the base, the origin of each
        joint's child link (7), the flange and the camera."""
        points = [np.zeros(3)]
        for link in range(FLANGE_LINK + 1):
            state = pybullet.getLinkState(
                self.body, link, computeForwardKinematics=True, physicsClientId=self._client
            )
            points.append(np.array(state[4]))
        points.append(self.camera_pose()[:3, 3])
        return np.array(points)

    def camera_pose(self) -> np.ndarray:
        """bTc (4, 4) = bTe·eMc."""
        return self.flange_pose() @ self.eMc

    def jacobian(self) -> np.ndarray:
        """The flange's geometric Jacobian (6, 7) in the base frame at the flange origin:
        (v_e, ω) = J·q̇."""
        positions = [
            float(pybullet.getJointState(self.body, j, physicsClientId=self._client)[0])
            for j in self._movable
        ]
        zeros = [0.0] * len(self._movable)
        lin, ang = pybullet.calculateJacobian(
            self.body,
            FLANGE_LINK,
            [0.0, 0.0, 0.0],
            positions,
            zeros,
            zeros,
            physicsClientId=self._client,
        )
        return np.vstack([np.array(lin), np.array(ang)])[:, :ARM_JOINTS]

    def joint_velocities(self, camera_twist: np.ndarray, dt: float) -> JointCommand:
        """The joint velocities that move the camera with ``camera_twist`` (6,) in its own
        frame, within the arm's limits over a step of ``dt`` s (module docstring)."""
        v = np.asarray(camera_twist, dtype=np.float64)
        if v.shape != (6,):
            raise ValueError(f"a camera twist must be (6,), got {v.shape}")
        if not np.all(np.isfinite(v)):
            return JointCommand(np.zeros(ARM_JOINTS), 0.0, 0.0, ())
        bTc, bTe = self.camera_pose(), self.flange_pose()
        # The camera's motion at the flange origin, in base axes: the camera seen from a
        # frame with the base's axes at the flange origin.
        camera = Frame(bTc[:3, :3], bTc[:3, 3] - bTe[:3, 3])
        xdot = np.concatenate(camera.twist_to_parent(v[:3], v[3:]))
        J = self.jacobian()
        free = np.ones(ARM_JOINTS, dtype=bool)
        lo = self.limits.lower + LIMIT_MARGIN_RAD
        hi = self.limits.upper - LIMIT_MARGIN_RAD
        qdot, w = np.zeros(ARM_JOINTS), 0.0
        for _ in range(ARM_JOINTS):
            qdot = np.zeros(ARM_JOINTS)
            if not free.any():
                break
            qdot[free], w = damped_least_squares(J[:, free], xdot)
            nxt = self.q + qdot * dt
            leaving = free & (((nxt > hi) & (qdot > 0)) | ((nxt < lo) & (qdot < 0)))
            if not leaving.any():
                break
            free &= ~leaving
        ratio = float(np.max(np.abs(qdot) / self.limits.velocity))
        scale = 1.0 if ratio <= 1.0 else 1.0 / ratio
        blocked = tuple(int(j) for j in np.flatnonzero(~free))
        return JointCommand(qdot * scale, scale, w, blocked)

    def reach(self, wTc: np.ndarray, tolerance: float = 1e-6, steps: int = 4000) -> None:
        """Move the joints until the camera is at ``wTc`` (4, 4), within ``tolerance`` (m and
        rad), through the limits as a command would: the camera twist toward the goal,
        (t, θu) of cTc* per second, in steps of 0.1 s. Raises ``ValueError`` when the arm cannot
        get there (out of reach, or past its limits)."""
        error = np.inf
        for _ in range(steps):
            cTg = np.linalg.inv(self.camera_pose()) @ wTc
            twist = pose_vector(cTg)
            error = float(np.max(np.abs(twist)))
            if error < tolerance:
                return
            self.step(self.joint_velocities(twist, 0.1).qdot, 0.1)
        raise ValueError(f"the arm cannot reach the camera pose (left {error:.3g} m or rad)")

    def step(self, qdot: np.ndarray, dt: float) -> None:
        """Hold ``qdot`` (7,) for ``dt`` s; positions stay inside the limits."""
        q = np.clip(self.q + np.asarray(qdot) * dt, self.limits.lower, self.limits.upper)
        self.set_q(q)


@dataclass(frozen=True)
class JointCommand:
    """``qdot`` (7,) rad/s; ``scale`` the velocity-limit scale applied (1 = none, 0 = the
    twist was not finite); ``manipulability`` w of the joints used; ``blocked`` the joints
    held at a position limit."""

    qdot: np.ndarray
    scale: float
    manipulability: float
    blocked: tuple[int, ...]
