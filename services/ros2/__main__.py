"""ROS 2 bridge, out: each command as ``cmd_vel`` (geometry_msgs/msg/Twist or TwistStamped,
REP-103 base frame) and each servo error as ``servo_state`` and ``feature_error``, published
natively over rmw_zenoh (``shared.ros2``). A zero twist goes out when the target is lost,
once no command came for ``run.stale_command_s``, and on shutdown."""

from __future__ import annotations

import time

import numpy as np

from shared.messages import Command, ServoError
from shared.ros2 import convert
from shared.ros2.node import Ros2Node
from shared.ros2.wire import DIAGNOSTIC, FLOAT64_ARRAY, TWIST, TWIST_STAMPED
from shared.runtime import Service, service_main

ZERO = np.zeros(3)


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    cfg = sc.ros2
    node = Ros2Node.of(svc.join(cfg.router), cfg)
    camera = convert.camera_frame(cfg)
    cmd_vel = node.publisher(cfg.cmd_vel, TWIST_STAMPED if cfg.cmd_vel_stamped else TWIST)
    state_pub = node.publisher(cfg.servo_state, DIAGNOSTIC)
    error_pub = node.publisher(cfg.feature_error, FLOAT64_ARRAY)
    inbox = svc.inbox(depth=16)
    moving, last_at = False, time.monotonic()

    def send(linear: np.ndarray, angular: np.ndarray, why: str) -> None:
        nonlocal moving
        cmd_vel.put(convert.twist_message(linear, angular, cfg.cmd_vel_stamped, cfg.frame_id))
        moving = bool(np.any(linear) or np.any(angular))
        svc.counters[why] += 1

    def until_stale() -> float:
        return max(0.0, last_at + sc.run.stale_command_s - time.monotonic()) if moving else 3600

    svc.log.info("ROS 2 node %s: %s", node.names.node, ", ".join(node.tokens))
    svc.ready()
    try:
        for msg in svc.each(inbox, until_stale):
            if isinstance(msg, ServoError):
                state_pub.put(convert.servo_state_message(msg, node.names.node))
                error_pub.put(convert.feature_error_message(msg))
                if msg.status == "lost" and moving:
                    send(ZERO, ZERO, "zero_lost")
                svc.seq = msg.seq
            elif isinstance(msg, Command):
                last_at = time.monotonic()
                send(*convert.base_twist(msg.model, msg.values, camera), "cmd_vel")
            elif moving and until_stale() <= 0:
                send(ZERO, ZERO, "zero_stale")
    finally:
        send(ZERO, ZERO, "zero_shutdown")


if __name__ == "__main__":
    service_main("ros2", loop)
