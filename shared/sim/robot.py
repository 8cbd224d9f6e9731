"""The simulated robot: pose state, command validation, limits and integration."""

from __future__ import annotations

import numpy as np

from shared.config import RobotConfig
from shared.geometry.kinematics import camera_twist, integrate_planar, saturate


class Robot:
    """A planar robot carrying the camera. ``pose`` (3,) = (x_m, z_m, theta_rad) in the
    ground frame of the desired pose (see ``shared.sim.kinematics``)."""

    def __init__(self, config: RobotConfig, pose: np.ndarray) -> None:
        self.config = config
        self.pose = np.asarray(pose, dtype=np.float64).copy()
        self.limits = np.array(
            [config.max_linear_mps, config.max_linear_mps, config.max_angular_rps]
        )

    def twist_for(self, model: str, values: np.ndarray) -> np.ndarray:
        """The camera twist (vx, vz, ωy) a command produces, saturated to the robot's limits
        (direction kept). Raises ``ValueError`` for a command of another robot model; a
        non-finite command gives zero."""
        if model != self.config.model:
            raise ValueError(f"command for a {model} robot, this robot is {self.config.model}")
        twist, _ = saturate(camera_twist(model, values, self.config.camera_offset_m), self.limits)
        return twist

    def step(self, twist: np.ndarray, dt: float) -> None:
        """Hold the camera twist for ``dt`` seconds (exact integration)."""
        self.pose = integrate_planar(self.pose, twist, dt)
