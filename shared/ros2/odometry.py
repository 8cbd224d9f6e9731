"""The base's odometry as a check of what it is told: the twist sent on ``cmd_vel`` against
the twist the base reports in ``odom`` (nav_msgs/Odometry, in its child frame base_link).
A base that ignores a commanded axis — a differential base told to move sideways (linear.y)
— or moves one the other way is found within seconds, and said once, naming the fix.

Per axis (linear.x, linear.y, angular.z): every odometry sample is compared with the command
in force ``LAG_S`` earlier (a base takes that long to follow), if that command was at least
``MIN_COMMAND`` on the axis; over ``SAMPLES`` such samples, the ratio of the measured to the
commanded speed (along the command's sign) says: below ``IGNORED`` the base ignores the
axis, below −0.5 it turns it the other way.
"""

from __future__ import annotations

import bisect
from dataclasses import dataclass, field

import numpy as np

AXES = ("linear.x", "linear.y", "angular.z")
MIN_COMMAND = (0.01, 0.01, 0.03)  # m/s, m/s, rad/s: smaller commands say nothing
LAG_S = 0.3
SAMPLES = 10
IGNORED = 0.2
INVERTED = -0.5
HISTORY_S = 5.0


@dataclass
class _Axis:
    commanded: float = 0.0  # Σ |command|
    measured: float = 0.0  # Σ measured · sign(command)
    samples: int = 0
    said: bool = False


@dataclass
class OdometryCheck:
    """Feed it every command sent (``commanded``) and every odometry twist received
    (``measured``), with their times (s, any one clock); ``measured`` returns what it has
    just found, each problem once."""

    _sent: list[tuple[float, np.ndarray]] = field(default_factory=list)
    _axes: dict[str, _Axis] = field(default_factory=lambda: {a: _Axis() for a in AXES})

    def commanded(self, t_s: float, linear: np.ndarray, angular: np.ndarray) -> None:
        self._sent.append((t_s, np.array([linear[0], linear[1], angular[2]], dtype=np.float64)))
        while self._sent and self._sent[0][0] < t_s - HISTORY_S:
            self._sent.pop(0)

    def _command_at(self, t_s: float) -> np.ndarray | None:
        times = [t for t, _ in self._sent]
        i = bisect.bisect_right(times, t_s) - 1
        return self._sent[i][1] if i >= 0 else None

    def measured(self, t_s: float, linear: np.ndarray, angular: np.ndarray) -> list[str]:
        """The problems these odometry samples settle, as sentences for the log."""
        command = self._command_at(t_s - LAG_S)
        if command is None:
            return []
        got = np.array([linear[0], linear[1], angular[2]], dtype=np.float64)
        found = []
        for i, name in enumerate(AXES):
            axis = self._axes[name]
            if axis.said or abs(command[i]) < MIN_COMMAND[i]:
                continue
            axis.commanded += abs(command[i])
            axis.measured += got[i] * np.sign(command[i])
            axis.samples += 1
            if axis.samples < SAMPLES:
                continue
            ratio = axis.measured / axis.commanded
            if ratio < INVERTED:
                axis.said = True
                found.append(
                    f"the base moves {name} the other way than commanded (odometry "
                    f"{ratio:+.2f}× cmd_vel): check the base driver's sign convention (REP-103) "
                    "and ros2.camera_rpy_rad"
                )
            elif ratio < IGNORED:
                axis.said = True
                fix = (
                    "a differential base cannot move sideways: set robot.model = 'unicycle' "
                    "(and robot.holonomic = false)"
                    if name == "linear.y"
                    else "is the base enabled, and its cmd_vel topic this one?"
                )
                found.append(
                    f"the base ignores {name} (odometry {ratio:+.2f}× cmd_vel over "
                    f"{axis.samples} samples): {fix}"
                )
        return found
