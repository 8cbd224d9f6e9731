"""ROS 2 bridge: each command as ``cmd_vel`` (geometry_msgs/msg/Twist or TwistStamped,
REP-103 base frame) and each servo error as ``servo_state`` and ``feature_error``, published
natively over rmw_zenoh (``shared.ros2``); ``~/enable`` (std_msgs/msg/Bool) pauses and resumes
servoing; ``odom``, where the base publishes it, checks that the base does what it is told
(``shared.ros2.odometry``). A zero twist goes out when the target is lost, once no command
came for ``run.stale_command_s``, and on shutdown."""

from __future__ import annotations

import time

import numpy as np

from vservo.shared.messages import Command, ServoError, ServoRequest
from vservo.shared.ros2 import convert
from vservo.shared.ros2.node import Input, Received, Ros2Node
from vservo.shared.ros2.odometry import OdometryCheck
from vservo.shared.ros2.wire import BOOL, DIAGNOSTIC, FLOAT64_ARRAY, ODOMETRY, TWIST, TWIST_STAMPED
from vservo.shared.runtime import Service, service_main

ZERO = np.zeros(3)


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    cfg = sc.ros2
    node = Ros2Node.of(svc.join(cfg.router), cfg)
    camera = convert.camera_frame(cfg)
    cmd_vel = node.publisher(cfg.cmd_vel, TWIST_STAMPED if cfg.cmd_vel_stamped else TWIST)
    state_pub = node.publisher(cfg.servo_state, DIAGNOSTIC)
    error_pub = node.publisher(cfg.feature_error, FLOAT64_ARRAY)
    request_pub = svc.bus.publisher(svc.bus.keys.servo_request)
    inbox = svc.inbox(depth=16)
    ros_inputs = {
        cfg.enable: Input(BOOL, lambda m: bool(m.data)),
        cfg.odom: Input(ODOMETRY, convert.twist_of_odometry),
    }
    node.subscribe(ros_inputs, depth=16, into=inbox)
    moving, last_at, odometry = False, time.monotonic(), OdometryCheck()

    def send(linear: np.ndarray, angular: np.ndarray, why: str) -> None:
        nonlocal moving
        cmd_vel.put(convert.twist_message(linear, angular, cfg.cmd_vel_stamped, cfg.frame_id))
        odometry.commanded(time.monotonic(), linear, angular)
        moving = bool(np.any(linear) or np.any(angular))
        svc.counters[why] += 1

    def until_stale() -> float:
        return max(0.0, last_at + sc.run.stale_command_s - time.monotonic()) if moving else 3600

    svc.log.info("ROS 2 node %s (%s): %s", node.names.node, cfg.distro, ", ".join(node.tokens))
    svc.ready()
    try:
        for msg in svc.each(inbox, until_stale):
            if isinstance(msg, Received) and msg.topic == cfg.enable:
                action = "resume" if msg.value else "pause"
                request_pub.put(
                    ServoRequest(seq=0, stamp=time.time(), action=action, by="~/enable")
                )
            elif isinstance(msg, Received):
                for problem in odometry.measured(time.monotonic(), *msg.value):
                    svc.log.warning("%s", problem)
                    svc.notes[f"odometry {len(svc.notes)}"] = problem
            elif isinstance(msg, ServoError):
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
