"""The data flow, written once: which key each service subscribes to, publishes and serves,
and the message type on each key. Services subscribe through it (``Service.inbox``), the
simulator and replay wait for the consumers it names, the fuzz test feeds every input it
lists, and ``docs/architecture.md`` shows it (a test keeps the two equal). The names are
``Keys`` attributes; see ``shared.keys`` for the key expressions.
"""

from __future__ import annotations

from dataclasses import dataclass

from vservo.shared.keys import Keys
from vservo.shared.messages import (
    Command,
    Image,
    Matches,
    Message,
    PreflightReport,
    ServoError,
    ServoRequest,
    State,
    Status,
)

MESSAGES: dict[str, type[Message]] = {
    "state": State,
    "image": Image,
    "reference": Image,
    "matches": Matches,
    "servo_error": ServoError,
    "command": Command,
    "servo_request": ServoRequest,
    "preflight": PreflightReport,
    "status_all": Status,
}


@dataclass(frozen=True)
class Flow:
    """A service's place in the data flow: ``inputs`` subscribed, ``outputs`` published,
    ``serves`` answered as queryables."""

    inputs: tuple[str, ...]
    outputs: tuple[str, ...]
    serves: tuple[str, ...] = ()


# simulator -> camera -> features -> controller -> simulator; the recorder hears everything;
# replay stands in for the simulator and the camera.
FLOW: dict[str, Flow] = {
    "simulator": Flow(inputs=("command",), outputs=("state",)),
    "camera": Flow(inputs=("state",), outputs=("image",), serves=("reference",)),
    # features serves the reference when it is a file (features.reference_image), the camera
    # when it renders it.
    "features": Flow(inputs=("image",), outputs=("matches",), serves=("reference",)),
    "controller": Flow(
        inputs=("matches", "servo_request"), outputs=("servo_error", "command", "preflight")
    ),
    "recorder": Flow(
        inputs=("state", "image", "matches", "servo_error", "command", "preflight", "status_all"),
        outputs=(),
    ),
    "replay": Flow(inputs=("command",), outputs=("state", "image"), serves=("reference",)),
    # ROS 2: the bridge's other side is a ROS 2 graph (cmd_vel, servo_state, image_raw, …),
    # and the simulated ROS 2 robot speaks only ROS 2 (docs/ros2.md).
    "ros2": Flow(inputs=("servo_error", "command"), outputs=("servo_request",)),
    "ros2_camera": Flow(inputs=(), outputs=("image",)),
    "ros2_robot": Flow(inputs=(), outputs=()),
    # a camera that is not ROS (OpenCV's VideoCapture) in place of the simulator and camera
    "opencv_camera": Flow(inputs=(), outputs=("image",)),
}


def inputs(keys: Keys, service: str) -> dict[str, type[Message]]:
    """{key expression: message type} of everything ``service`` subscribes to."""
    return {getattr(keys, name): MESSAGES[name] for name in FLOW[service].inputs}


def consumers(name: str, among: tuple[str, ...]) -> list[str]:
    """The services of ``among`` that subscribe to the key ``name`` (a ``Keys`` attribute)."""
    return [s for s in among if name in FLOW[s].inputs]
