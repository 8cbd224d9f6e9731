"""The simulated robots: pose state, command validation, limits and integration — a planar
robot's kinematics, and an arm's through ``shared.sim.arm``."""

from __future__ import annotations

import dataclasses
import math
from typing import TypedDict

import numpy as np

from vservo.shared.config import ConfigError, PerturbationConfig, RobotConfig, Scenario
from vservo.shared.geometry.frames import pose_vector
from vservo.shared.geometry.kinematics import camera_twist, integrate_planar, saturate
from vservo.shared.sim.arm import ARM_JOINTS, arm_at_goal, camera_start


class Reading(TypedDict):
    """What the simulator's ``State`` says of a robot besides its tick and twist."""

    pose: np.ndarray
    joints: np.ndarray | None
    joint_velocities: np.ndarray | None
    links: np.ndarray | None


def _faults(pert: PerturbationConfig, n: int) -> np.ndarray:
    """The factor on each command component of a simulated robot with faults
    (``perturbations.command_scale``; all 1 without)."""
    return np.asarray(pert.command_scale, dtype=np.float64) if pert.command_scale else np.ones(n)


class Robot:
    """A planar robot carrying the camera. ``pose`` (3,) = (x_m, z_m, theta_rad) in the
    ground frame of the desired pose (see ``shared.sim.kinematics``); it is also the ``state``
    a restart resumes from. ``faults``: what the robot really does, when it is not what it
    is told (``perturbations.command_scale``, ``perturbations.camera_yaw_error_rad``)."""

    def __init__(
        self, config: RobotConfig, pose: np.ndarray, faults: PerturbationConfig | None = None
    ) -> None:
        self.config = config
        self.pose = np.asarray(pose, dtype=np.float64).copy()
        self.limits = np.array(config.limits)
        faults = faults or PerturbationConfig()
        self.scale = _faults(faults, len(config.command_limits))
        yaw = faults.camera_yaw_error_rad  # the camera looks this far right of forward
        self.mounting = np.array(
            [
                [math.cos(yaw), -math.sin(yaw), 0.0],
                [math.sin(yaw), math.cos(yaw), 0.0],
                [0.0, 0.0, 1.0],
            ]
        )

    def twist_for(self, model: str, values: np.ndarray) -> np.ndarray:
        """The camera twist (vx, vz, ωy) a command produces, saturated to the robot's limits
        (direction kept). Raises ``ValueError`` for a command of another robot model; a
        non-finite command gives zero."""
        if model != self.config.model:
            raise ValueError(f"command for a {model} robot, this robot is {self.config.model}")
        values = np.asarray(values, dtype=np.float64) * self.scale
        twist = self.mounting @ camera_twist(model, values, self.config.camera_offset_m)
        return saturate(twist, self.limits)[0]

    @property
    def state(self) -> np.ndarray:
        return self.pose.copy()

    def reading(self) -> Reading:
        """What the simulator's ``State`` says of the robot: its pose (no joints)."""
        return {"pose": self.pose.copy(), "joints": None, "joint_velocities": None, "links": None}

    def close(self) -> None:
        pass

    def step(self, twist: np.ndarray, dt: float) -> None:
        """Hold the camera twist for ``dt`` seconds (exact integration)."""
        self.pose = integrate_planar(self.pose, twist, dt)


class ArmRobot:
    """The simulator's arm (the interface of ``shared.sim.robot.Robot``): the Panda in a
    pybullet client of its own, at the scenario's start (``start.cMo``) or at ``joints``
    (7,) when resuming. ``pose`` (6,) is cdMc as (t m, θu rad), the pose error; ``state``
    the joint positions that a restart resumes from."""

    def __init__(self, scenario: Scenario, joints: np.ndarray | None = None) -> None:
        r = scenario.robot
        self.arm = arm_at_goal(r)
        self.goal_q = self.arm.q.copy()
        self.wTcd = self.arm.camera_pose()
        self.cdTw = np.linalg.inv(self.wTcd)  # the desired camera's view of the base frame
        if joints is None:
            start = camera_start(self.wTcd, scenario.target.distance_m, scenario.start.cMo)
            try:
                self.arm.reach(start)
            except ValueError as exc:
                self.close()
                raise ConfigError(
                    f"start.cMo = {list(scenario.start.cMo)}: {exc}; choose a start nearer the goal"
                ) from None
        else:
            self.arm.set_q(joints)
        self.limits = np.array(r.limits)
        self.scale = _faults(scenario.perturbations, len(r.command_limits))
        self.joint_velocities = np.zeros(ARM_JOINTS)

    def close(self) -> None:
        self.arm.close()

    @property
    def pose(self) -> np.ndarray:
        return pose_vector(self.cdTw @ self.arm.camera_pose())

    @property
    def state(self) -> np.ndarray:
        return self.arm.q.copy()

    def reading(self) -> Reading:
        """What the simulator's ``State`` says of the arm: the camera's pose error, the joint
        positions and the joint velocities of the last step, the arm's skeleton in the desired
        camera's frame."""
        skeleton = self.arm.skeleton()
        points = np.column_stack([skeleton, np.ones(len(skeleton))])
        return {
            "pose": self.pose,
            "joints": self.arm.q.copy(),
            "joint_velocities": self.joint_velocities.copy(),
            "links": (points @ self.cdTw.T)[:, :3],
        }

    def twist_for(self, model: str, values: np.ndarray) -> np.ndarray:
        """The camera twist (6,) of a ``camera6`` command, saturated to the limits with its
        direction kept; ``ValueError`` for another model's command, zero if not finite."""
        if model != "camera6":
            raise ValueError(f"command for a {model} robot, this robot is an arm (camera6)")
        twist, _ = saturate(np.asarray(values, dtype=np.float64) * self.scale, self.limits)
        return twist

    def step(self, twist: np.ndarray, dt: float) -> None:
        """Hold the camera twist for ``dt`` seconds through the joints, within their limits."""
        cmd = self.arm.joint_velocities(twist, dt)
        self.arm.step(cmd.qdot, dt)
        self.joint_velocities = cmd.qdot


def simulated_base(scenario: Scenario) -> Scenario:
    """The scenario as vservo's simulated ROS 2 robot runs it: with the base
    ``ros2.simulated_base`` says it has, when that is not the one ``[robot]`` describes — a
    differential base (a unicycle whose camera is ``ros2.camera_xyz_m[0]`` ahead of the
    axle) or a holonomic one (planar3): a real robot does what its base can, whatever vservo
    was told."""
    base, r = scenario.ros2.simulated_base, scenario.robot
    if base == "differential" and r.model != "unicycle":
        r = dataclasses.replace(
            r, model="unicycle", holonomic=False, camera_offset_m=scenario.ros2.camera_xyz_m[0]
        )
    elif base == "holonomic" and r.model != "planar3":
        r = dataclasses.replace(r, model="planar3", holonomic=True)
    return dataclasses.replace(scenario, robot=r)


def make_robot(scenario: Scenario, state: np.ndarray | None = None) -> Robot | ArmRobot:
    """The scenario's simulated robot at its start, or at ``state`` (a restart's)."""
    if scenario.robot.model == "arm":
        return ArmRobot(scenario, state)
    s = scenario.start
    pose = np.array([s.x_m, s.z_m, s.theta_rad]) if state is None else state
    return Robot(scenario.robot, pose, scenario.perturbations)
