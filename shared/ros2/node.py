"""A ROS 2 node over rmw_zenoh on a ``Bus``: its liveliness tokens (so that ``ros2 node
list`` and ``ros2 topic info -v`` show it), publishers that attach what rmw_zenoh subscribers
require, and subscriptions that check type, hash, attachment and content before anything
reaches the loop (``shared.ros2.wire``)."""

from __future__ import annotations

import itertools
import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from vservo.shared.bus import Bus, Inbox
from vservo.shared.config.ros2 import Ros2Config
from vservo.shared.keys import Ros2Names
from vservo.shared.ros2.wire import DEFAULT_QOS, Attachment, QoS, RosType, check_key, gid_of

NODE_ID = 0


@dataclass(frozen=True)
class Received:
    """A checked sample: ``topic`` as subscribed, ``value`` what its input's ``convert``
    made of the message, ``attachment`` its sequence number, time and publisher GID."""

    topic: str
    value: Any
    attachment: Attachment


@dataclass(frozen=True)
class Input:
    """What a subscription takes on one topic: ``ros_type``, and ``convert`` from the
    message to the value the loop gets (raising ``Ros2Error`` rejects the sample)."""

    ros_type: RosType
    convert: Callable[[Any], Any] = lambda msg: msg
    qos: QoS = DEFAULT_QOS


class Ros2Publisher:
    """Publishes one topic: CDR payload plus the 33-byte attachment, sequence numbers from
    1. Best-effort topics drop under congestion, reliable ones block."""

    def __init__(self, node: Ros2Node, topic: str, ros_type: RosType, qos: QoS) -> None:
        ros_type = ros_type.on(node.distro)
        self.ros_type = ros_type
        self.key = node.names.topic(topic, ros_type.dds, ros_type.hash)
        self.token = node.declare("MP", topic, ros_type, qos)
        self.gid = gid_of(self.token)
        self._pub = node.bus.publisher(self.key, latest=qos.reliability == "best_effort")
        self._seq = 0

    def put(self, msg: Any) -> None:
        self._seq += 1
        attachment = Attachment(self._seq, time.time_ns(), self.gid).encode()
        self._pub.put_bytes(self.ros_type.serialize(msg), attachment)

    @property
    def published(self) -> int:
        return self._seq


class Ros2Node:
    """One node of the session ``bus`` on the ROS 2 release ``distro`` (``jazzy``,
    ``humble``): node id 0, entity ids 1, 2, … in declaration order. ``tokens`` lists every
    liveliness token it declared."""

    def __init__(self, bus: Bus, names: Ros2Names, distro: str = "jazzy") -> None:
        self.bus = bus
        self.names = names
        self.distro = distro
        self.tokens: list[str] = []
        self._ids = itertools.count(NODE_ID + 1)
        self._token(names.node_token(NODE_ID))

    @classmethod
    def of(cls, bus: Bus, cfg: Ros2Config, node: str | None = None) -> Ros2Node:
        """The node ``node`` (default ``cfg.node_name``) of ``cfg``'s domain and namespace
        on the session ``bus``."""
        return cls(bus, cfg.names(bus.zid, node), cfg.distro)

    def _token(self, key: str) -> str:
        self.bus.declare_token(key)
        self.tokens.append(key)
        return key

    def declare(self, kind: str, topic: str, ros_type: RosType, qos: QoS) -> str:
        """Declare the token of a publisher (``MP``) or subscription (``MS``)."""
        ros_type = ros_type.on(self.distro)
        token = self.names.entity_token(
            NODE_ID, next(self._ids), kind, topic, ros_type.dds, ros_type.hash, qos.token
        )
        return self._token(token)

    def publisher(self, topic: str, ros_type: RosType, qos: QoS = DEFAULT_QOS) -> Ros2Publisher:
        return Ros2Publisher(self, topic, ros_type, qos)

    def subscribe(
        self,
        inputs: Mapping[str, Input],
        *,
        depth: int,
        max_bytes: int | None = None,
        into: Inbox[Any] | None = None,
    ) -> Inbox[Received]:
        """One inbox of every topic of ``inputs``. The Zenoh subscription hears the topic
        under any type, so that a sample of another type or definition (hash) is counted as
        rejected under the topic's key, as is one without a valid attachment, malformed CDR
        or content its input's ``convert`` refuses. The tokens follow the subscription: a
        publisher that sees them reaches it. ``into``: deliver into an existing inbox (the
        service's own, so that one loop hears vservo's messages and ROS 2's)."""

        def decoder(topic: str, spec: Input) -> Callable[[str, bytes, bytes | None], Received]:
            ros_type = spec.ros_type.on(self.distro)

            def decode(key: str, payload: bytes, attachment: bytes | None) -> Received:
                check_key(key, ros_type)
                meta = Attachment.decode(attachment)
                return Received(topic, spec.convert(ros_type.deserialize(payload)), meta)

            return decode

        inbox = self.bus.subscribe_raw(
            {self.names.topic_any_type(t): decoder(t, spec) for t, spec in inputs.items()},
            depth=depth,
            max_bytes=max_bytes,
            into=into,
        )
        for topic, spec in inputs.items():
            self.declare("MS", topic, spec.ros_type, spec.qos)
        return inbox
