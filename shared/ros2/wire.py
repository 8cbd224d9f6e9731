"""The ROS 2 wire format as rmw_zenoh speaks it (ros2/rmw_zenoh, docs/design.md).

- Payloads are CDR (little-endian, with the 4-byte encapsulation header), serialised and
  checked by rosbags' typestore of the robot's ROS 2 release, which also computes the
  REP-2016 type hashes (``RIHS01_…``) that key expressions carry from Jazzy on. Humble has no
  type hashes: rmw_zenoh's Humble branch writes the constant ``TypeHashNotSupported`` in
  their place, in data keys and liveliness tokens alike (its docs/design.md).
- Every sample carries a 33-byte attachment: the publisher's sequence number (int64 LE), the
  source timestamp (int64 LE, ns since the Unix epoch), the GID length (one byte, 16) and
  the 16-byte GID. rmw_zenoh drops samples without it; so do we.
- An entity's GID is the XXH3-128 hash of its liveliness token (low 64 bits first, each
  little-endian), as rmw_zenoh derives it, so that tools matching GIDs to the graph agree.
- A QoS profile travels in liveliness tokens as
  ``<reliability>:<durability>:<history>,<depth>:<deadline s>,<ns>:<lifespan s>,<ns>:
  <liveliness>,<lease s>,<ns>``, each part empty when it is rmw_zenoh's default (reliable,
  volatile, keep-last, depth 42, infinite durations, automatic liveliness).
"""

from __future__ import annotations

import struct
from dataclasses import dataclass, replace
from functools import cache
from typing import Any, Literal

import xxhash
from rosbags.serde import SerdeError
from rosbags.typesys import Stores, get_typestore

from vservo.shared.messages import MessageError

DISTROS = ("jazzy", "humble")
TYPESTORES = {
    "jazzy": get_typestore(Stores.ROS2_JAZZY),
    "humble": get_typestore(Stores.ROS2_HUMBLE),
}
TYPESTORE = TYPESTORES["jazzy"]  # builds the messages: the two agree on every type used here
NO_TYPE_HASH = "TypeHashNotSupported"  # Humble's placeholder for the hash
ATTACHMENT = struct.Struct("<qqB16s")  # sequence number, source timestamp ns, GID length, GID
GID_SIZE = 16
MAX_CDR_BYTES = 64 * 1024 * 1024


class Ros2Error(MessageError):
    """A ROS 2 sample that is not a valid message of the expected type (malformed CDR, a
    wrong type or hash, no or a bad attachment, fields that disagree)."""


@dataclass(frozen=True)
class RosType:
    """A ROS 2 message type: ``name`` (``geometry_msgs/msg/Twist``) on the ROS 2 release
    ``distro``; the DDS name keys carry (``geometry_msgs::msg::dds_::Twist_``) and the type
    hash: RIHS01 of its definition, or Humble's ``TypeHashNotSupported``."""

    name: str
    distro: str = "jazzy"

    def __post_init__(self) -> None:
        if self.distro not in DISTROS:
            raise ValueError(f"unknown ROS 2 release {self.distro!r} ({', '.join(DISTROS)})")

    def on(self, distro: str) -> RosType:
        """This type on the release ``distro``."""
        return replace(self, distro=distro)

    @property
    def dds(self) -> str:
        package, kind, leaf = self.name.split("/")
        return f"{package}::{kind}::dds_::{leaf}_"

    @property
    def hash(self) -> str:
        return NO_TYPE_HASH if self.distro == "humble" else _type_hash(self.name)

    @property
    def _store(self) -> Any:
        return TYPESTORES[self.distro]

    @property
    def msgdef(self) -> str:
        """The ``ros2msg`` definition with its dependencies (what MCAP schemas hold)."""
        return str(self._store.generate_msgdef(self.name, ros_version=2)[0])

    def cls(self) -> Any:
        """The rosbags message class, to build a message: ``Twist.cls()(linear=…, …)``."""
        return self._store.types[self.name]

    def serialize(self, msg: Any) -> bytes:
        return bytes(self._store.serialize_cdr(msg, self.name))

    def deserialize(self, payload: bytes) -> Any:
        """The message in ``payload``; ``Ros2Error`` for anything rosbags cannot read whole."""
        if len(payload) > MAX_CDR_BYTES:
            raise Ros2Error(f"{self.name}: {len(payload)} bytes is too large")
        if len(payload) < 4 or payload[:2] not in (b"\x00\x01", b"\x00\x00"):
            raise Ros2Error(f"{self.name}: no CDR encapsulation header")
        try:
            return self._store.deserialize_cdr(payload, self.name)
        except (SerdeError, ValueError, IndexError, struct.error, UnicodeDecodeError) as exc:
            raise Ros2Error(f"{self.name}: malformed CDR ({exc})") from None


@cache
def _type_hash(name: str) -> str:
    return str(TYPESTORE.hash_rihs01(name))


TWIST = RosType("geometry_msgs/msg/Twist")
TWIST_STAMPED = RosType("geometry_msgs/msg/TwistStamped")
POSE_STAMPED = RosType("geometry_msgs/msg/PoseStamped")
IMAGE = RosType("sensor_msgs/msg/Image")
CAMERA_INFO = RosType("sensor_msgs/msg/CameraInfo")
ODOMETRY = RosType("nav_msgs/msg/Odometry")
DIAGNOSTIC = RosType("diagnostic_msgs/msg/DiagnosticStatus")
FLOAT64_ARRAY = RosType("std_msgs/msg/Float64MultiArray")
JOINT_STATE = RosType("sensor_msgs/msg/JointState")
BOOL = RosType("std_msgs/msg/Bool")


@dataclass(frozen=True)
class QoS:
    """The QoS of a publisher or subscription, as rmw_zenoh writes it in a token."""

    reliability: Literal["reliable", "best_effort"] = "reliable"
    durability: Literal["volatile", "transient_local"] = "volatile"
    depth: int = 10

    @property
    def token(self) -> str:
        reliability = "" if self.reliability == "reliable" else "2"
        durability = "" if self.durability == "volatile" else "1"
        depth = "" if self.depth == 42 else str(self.depth)
        return f"{reliability}:{durability}:,{depth}:,:,:,,"


SENSOR_QOS = QoS("best_effort", "volatile", 5)  # rclcpp's SensorDataQoS
DEFAULT_QOS = QoS()


def gid_of(token: str) -> bytes:
    """The 16-byte GID rmw_zenoh derives from an entity's liveliness token."""
    return xxhash.xxh3_128_intdigest(token.encode()).to_bytes(GID_SIZE, "little")


@dataclass(frozen=True)
class Attachment:
    """What rides with every sample: ``seq`` (the publisher's count, from 1), ``stamp_ns``
    (source time, ns since the Unix epoch) and the publisher's ``gid``."""

    seq: int
    stamp_ns: int
    gid: bytes

    def encode(self) -> bytes:
        return ATTACHMENT.pack(self.seq, self.stamp_ns, GID_SIZE, self.gid)

    @classmethod
    def decode(cls, raw: bytes | None) -> Attachment:
        if raw is None:
            raise Ros2Error("no attachment (rmw_zenoh sends a sequence number, time and GID)")
        if len(raw) != ATTACHMENT.size:
            raise Ros2Error(f"an attachment of {len(raw)} bytes, expected {ATTACHMENT.size}")
        seq, stamp_ns, size, gid = ATTACHMENT.unpack(raw)
        if size != GID_SIZE:
            raise Ros2Error(f"an attachment with a GID of {size} bytes, expected {GID_SIZE}")
        return cls(seq, stamp_ns, gid)


def check_key(key: str, ros_type: RosType) -> None:
    """Raise ``Ros2Error`` unless the sample's key ends in ``ros_type``'s DDS name and hash
    (a subscription on ``topic_any_type`` hears every type)."""
    parts = key.rsplit("/", 2)
    if len(parts) != 3 or parts[1] != ros_type.dds:
        raise Ros2Error(f"{key}: not a {ros_type.name}")
    if parts[2] != ros_type.hash:
        other = "humble" if ros_type.distro == "jazzy" else "jazzy"
        why = (
            f"a ROS 2 {other} node's: set ros2.distro = {other!r}"
            if parts[2] == ros_type.on(other).hash
            else "another definition of the type"
        )
        raise Ros2Error(
            f"{key}: type hash {parts[2]} is not {ros_type.name}'s {ros_type.hash} ({why})"
        )
