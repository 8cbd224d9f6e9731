"""Every Zenoh key expression vservo uses, and nowhere else.

All keys live under ``vservo/<robot>/…`` so that several robots, runs or test cases can share
one Zenoh network without hearing each other. ``robot`` is a single key chunk: letters, digits,
``-`` and ``_``. A stack that serves one run after another (``deploy.supervisor``: episodes)
moves the data flow and the liveliness tokens of run N ≥ 1 to ``vservo/<robot>/e<N>/…``, so
that no message of one run can reach the next; status, supervisor and episode keys stay on
``vservo/<robot>/``.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

ROOT = "vservo"
SERVICES = ("simulator", "camera", "features", "controller", "recorder")
# replay stands in for the simulator and the camera when a recording is fed back; ros2 and
# ros2_camera bridge to a ROS 2 graph (out and in), ros2_robot is a simulated robot that
# speaks only ROS 2; opencv_camera is a camera that is not ROS.
ALL_SERVICES = (*SERVICES, "replay", "ros2", "ros2_camera", "ros2_robot", "opencv_camera")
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
    episode: int = 0  # the run of a stack that serves one after another (0: its first)

    def __post_init__(self) -> None:
        check_chunk(self.robot)
        if not isinstance(self.episode, int) or self.episode < 0:
            raise ValueError(f"an episode is a number ≥ 0 (got {self.episode!r})")

    @property
    def namespace(self) -> str:
        """The robot's keys: status, supervisor, episodes."""
        return f"{ROOT}/{self.robot}"

    @property
    def space(self) -> str:
        """The current episode's keys: the data flow and the liveliness tokens."""
        return self.namespace + (f"/e{self.episode}" if self.episode else "")

    def of_episode(self, episode: int) -> Keys:
        return Keys(self.robot, episode)

    # Data flow: simulator -> camera -> features -> controller -> simulator.
    @property
    def state(self) -> str:
        """Simulator state (tick, true camera pose), one per tick."""
        return f"{self.space}/sim/state"

    @property
    def image(self) -> str:
        """Camera image of one state."""
        return f"{self.space}/camera/image"

    @property
    def reference(self) -> str:
        """Queryable: the camera image at the desired pose."""
        return f"{self.space}/camera/reference"

    @property
    def matches(self) -> str:
        """Matches against the reference, inlier mask and homography, one per image."""
        return f"{self.space}/features/matches"

    @property
    def servo_error(self) -> str:
        """Servo error vector, norm and convergence flag, one per matches message."""
        return f"{self.space}/control/error"

    @property
    def command(self) -> str:
        """Velocity command for the robot, one per matches message."""
        return f"{self.space}/control/command"

    @property
    def servo_request(self) -> str:
        """Requests to the controller (pause, resume, check), from ``vservo servo`` or the
        ROS 2 bridge: on the robot's keys, whatever run its stack serves."""
        return f"{self.namespace}/control/request"

    @property
    def preflight(self) -> str:
        """The pre-flight check's report, one per check."""
        return f"{self.namespace}/control/preflight"

    # Supervision.
    def status(self, service: str) -> str:
        """Periodic status (state, counters) of one service."""
        return f"{self.namespace}/status/{check_chunk(service, 'service name')}"

    @property
    def status_all(self) -> str:
        return f"{self.namespace}/status/*"

    def alive(self, service: str) -> str:
        """Liveliness token of a ready service (or of the supervisor)."""
        return f"{self.space}/alive/{check_chunk(service, 'service name')}"

    @property
    def alive_all(self) -> str:
        return f"{self.space}/alive/*"

    @property
    def supervisor(self) -> str:
        """Queryable: the supervisor's table of services."""
        return f"{self.namespace}/supervisor/status"

    @property
    def episodes(self) -> str:
        """The supervisor's episode announcements (``shared.messages.Episode``), and a
        queryable answering the current one."""
        return f"{self.namespace}/supervisor/episode"

    @staticmethod
    def service_of(key: str) -> str:
        """The last chunk of a status or liveliness key: the service name."""
        return key.rsplit("/", 1)[-1]


# ROS 2 over rmw_zenoh (ros2/rmw_zenoh, docs/design.md: "Topic and Service name mapping to
# Zenoh key expressions" and "Graph Cache"). Names follow ROS 2's rules: a topic name is
# letters, digits, '_' and '/' separators, relative to the node's namespace unless it starts
# with '/'.
ROS2_GRAPH = "@ros2_lv"
_ROS_NAME = re.compile(r"^(/|~/)?[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*$")
_ROS_NODE = re.compile(r"^[A-Za-z_][A-Za-z0-9_]*$")
ENTITY_KINDS = ("NN", "MP", "MS", "SS", "SC")  # node, publisher, subscription, server, client


def check_ros_name(name: str, what: str) -> str:
    """Return ``name`` if it is a valid ROS 2 topic or namespace name, else ``ValueError``.
    A topic may be private to its node (``~/enable``)."""
    if not isinstance(name, str) or not _ROS_NAME.match(name):
        raise ValueError(
            f"{what} must be a ROS 2 name: letters, digits and '_' in '/'-separated tokens, "
            f"none starting with a digit, or a private name '~/…' (got {name!r})"
        )
    return name


def mangle(name: str) -> str:
    """A name as one key chunk: every '/' becomes '%', and an empty name is '%'."""
    return name.replace("/", "%") or "%"


@dataclass(frozen=True)
class Ros2Names:
    """The key expressions of one ROS 2 node over rmw_zenoh.

    ``domain_id``: ``ROS_DOMAIN_ID``. ``namespace``: the node's namespace, absolute
    (``/robot1``) or empty. ``node``: the node name. ``zid``: the Zenoh session's id, which
    prefixes every liveliness token of the session's entities. Data keys are
    ``<domain>/<fully qualified topic without its leading '/'>/<DDS type>/<type hash>``; tokens
    ``@ros2_lv/<domain>/<zid>/<node id>/<entity id>/<kind>/<enclave>/<namespace>/<node>``
    and, for a publisher or subscription, ``/<topic>/<DDS type>/<type hash>/<QoS>``, with
    names mangled (``mangle``).
    """

    domain_id: int = 0
    namespace: str = ""
    node: str = "vservo"
    zid: str = "0"

    def __post_init__(self) -> None:
        if not 0 <= self.domain_id <= 232:
            raise ValueError(f"ROS 2 domain id must be 0…232 (got {self.domain_id})")
        if self.namespace:
            check_ros_name(self.namespace, "the ROS 2 namespace")
            if not self.namespace.startswith("/"):
                raise ValueError(f"the ROS 2 namespace must start with '/' ({self.namespace!r})")
        if not _ROS_NODE.match(self.node):
            raise ValueError(f"a ROS 2 node name is letters, digits and '_' ({self.node!r})")

    def qualified(self, topic: str) -> str:
        """The fully qualified name of ``topic``: itself if absolute, under the namespace if
        relative (``cmd_vel`` in ``/robot1`` is ``/robot1/cmd_vel``), under the node if
        private (``~/enable`` of the node ``vservo`` in ``/robot1`` is
        ``/robot1/vservo/enable``)."""
        check_ros_name(topic, "a ROS 2 topic name")
        if topic.startswith("~/"):
            return f"{self.namespace}/{self.node}/{topic[2:]}"
        return topic if topic.startswith("/") else f"{self.namespace}/{topic}"

    def topic(self, topic: str, dds_type: str, type_hash: str) -> str:
        """The data key of ``topic`` for one type, e.g.
        ``0/cmd_vel/geometry_msgs::msg::dds_::Twist_/RIHS01_9c45…``."""
        return f"{self.domain_id}/{self.qualified(topic)[1:]}/{dds_type}/{type_hash}"

    def topic_any_type(self, topic: str) -> str:
        """The data keys of ``topic`` for every type and hash: a subscription on it also
        hears, and can count, samples of a wrong type or definition."""
        return f"{self.domain_id}/{self.qualified(topic)[1:]}/*/*"

    @property
    def graph_all(self) -> str:
        """Every liveliness token of the domain (what ``ros2 node list`` reads)."""
        return f"{ROS2_GRAPH}/{self.domain_id}/**"

    def _prefix(self, node_id: int, entity_id: int, kind: str) -> str:
        if kind not in ENTITY_KINDS:
            raise ValueError(f"unknown ROS 2 entity kind {kind!r}")
        return (
            f"{ROS2_GRAPH}/{self.domain_id}/{self.zid}/{node_id}/{entity_id}/{kind}/"
            f"{mangle('')}/{mangle(self.namespace)}/{self.node}"
        )

    def node_token(self, node_id: int) -> str:
        """The node's liveliness token (kind ``NN``; its entity id is its node id)."""
        return self._prefix(node_id, node_id, "NN")

    def entity_token(
        self,
        node_id: int,
        entity_id: int,
        kind: str,
        topic: str,
        dds_type: str,
        type_hash: str,
        qos: str,
    ) -> str:
        """The liveliness token of a publisher (``MP``) or subscription (``MS``) of the
        node on ``topic``; ``qos`` as ``shared.ros2.wire.QoS.token``."""
        name = mangle(self.qualified(topic))
        return f"{self._prefix(node_id, entity_id, kind)}/{name}/{dds_type}/{type_hash}/{qos}"
