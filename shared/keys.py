"""Every Zenoh key expression vservo uses, and nowhere else.

All keys live under ``vservo/<robot>/…`` so that several robots, runs or test cases can share
one Zenoh network without hearing each other. ``robot`` is a single key chunk: letters, digits,
``-`` and ``_``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "vservo"
SERVICES = ("simulator", "camera", "features", "controller", "recorder")
# replay stands in for the simulator and the camera when a recording is fed back.
ALL_SERVICES = (*SERVICES, "replay")
_CHUNK = re.compile(r"^[A-Za-z0-9_-]+$")


def check_chunk(name: str, what: str = "robot name") -> str:
    """Return ``name`` if it is one valid key chunk, else raise ``ValueError``."""
    if not isinstance(name, str) or not _CHUNK.match(name):
        raise ValueError(f"{what} must be letters, digits, '-' or '_' (got {name!r})")
    return name


@dataclass(frozen=True)
class Keys:
    """The key expressions of one robot's namespace ``vservo/<robot>``."""

    robot: str = "robot0"

    def __post_init__(self) -> None:
        check_chunk(self.robot)

    @property
    def namespace(self) -> str:
        return f"{ROOT}/{self.robot}"

    # Data flow: simulator -> camera -> features -> controller -> simulator.
    @property
    def state(self) -> str:
        """Simulator state (tick, true camera pose), one per tick."""
        return f"{self.namespace}/sim/state"

    @property
    def image(self) -> str:
        """Camera image of one state."""
        return f"{self.namespace}/camera/image"

    @property
    def reference(self) -> str:
        """Queryable: the camera image at the desired pose."""
        return f"{self.namespace}/camera/reference"

    @property
    def matches(self) -> str:
        """Matches against the reference, inlier mask and homography, one per image."""
        return f"{self.namespace}/features/matches"

    @property
    def servo_error(self) -> str:
        """Servo error vector, norm and convergence flag, one per matches message."""
        return f"{self.namespace}/control/error"

    @property
    def command(self) -> str:
        """Velocity command for the robot, one per matches message."""
        return f"{self.namespace}/control/command"

    # Supervision.
    def status(self, service: str) -> str:
        """Periodic status (state, counters) of one service."""
        return f"{self.namespace}/status/{check_chunk(service, 'service name')}"

    @property
    def status_all(self) -> str:
        return f"{self.namespace}/status/*"

    def alive(self, service: str) -> str:
        """Liveliness token of a ready service (or of the supervisor)."""
        return f"{self.namespace}/alive/{check_chunk(service, 'service name')}"

    @property
    def alive_all(self) -> str:
        return f"{self.namespace}/alive/*"

    @property
    def supervisor(self) -> str:
        """Queryable: the supervisor's table of services."""
        return f"{self.namespace}/supervisor/status"

    @staticmethod
    def service_of(key: str) -> str:
        """The last chunk of a status or liveliness key: the service name."""
        return key.rsplit("/", 1)[-1]
