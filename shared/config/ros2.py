"""The ``[ros2]`` section: vservo as a ROS 2 node over rmw_zenoh (``services/ros2``), and
its stand-in robot that speaks only ROS 2 (``services/ros2_robot``)."""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from vservo.shared.config.toml import require
from vservo.shared.keys import Ros2Names, check_ros_name

# The camera optical frame (x right, y down, z forward) of a camera looking along the base's
# x axis (REP-103: x forward, y left, z up).
OPTICAL_RPY = (-math.pi / 2, 0.0, -math.pi / 2)


@dataclass(frozen=True)
class Ros2Config:
    """``enabled``: run the ROS 2 bridge. ``distro``: the robot's ROS 2 release — ``jazzy``
    (and later: type hashes in key expressions, REP-2016) or ``humble`` (rmw_zenoh's Humble
    branch writes ``TypeHashNotSupported`` where the hash goes). ``domain_id``
    (``ROS_DOMAIN_ID``), ``namespace`` (absolute, or empty) and ``node_name`` name the node.
    ``router``: the Zenoh endpoint of the ROS 2 graph's router (``rmw_zenohd``, e.g.
    ``tcp/127.0.0.1:7447``), joined as a client; empty: the stack's own hub, which ROS 2
    nodes can join as they would join ``rmw_zenohd``.

    Out: ``cmd_vel`` (geometry_msgs/msg/Twist, or TwistStamped with ``cmd_vel_stamped``, in
    ``frame_id`` — the base frame), converted from the camera-frame command through the
    camera's pose in the base frame, ``camera_xyz_m`` and ``camera_rpy_rad`` (as a URDF
    joint base → camera optical frame; the default looks along the base's x). The unicycle's
    (v, ω) go out as linear.x and angular.z. A zero twist goes out when the target is lost,
    when no command came for ``run.stale_command_s`` and on shutdown. ``servo_state``
    (diagnostic_msgs/msg/DiagnosticStatus) and ``feature_error``
    (std_msgs/msg/Float64MultiArray) report the servo error.

    In, with ``camera.source = "ros2"``: ``image`` (sensor_msgs/msg/Image: rgb8, bgr8 or
    mono8) and ``camera_info`` (sensor_msgs/msg/CameraInfo: the camera's K and distortion, or
    with ``camera.intrinsics = "config"`` a check that it is ``[camera]``'s). ``rectified``:
    the image topic is already rectified (image_proc's ``image_rect``): its intrinsics are
    camera_info's P and it has no distortion. ``odom`` (nav_msgs/msg/Odometry), when the
    robot publishes it: the base's measured twist, compared with the commanded one
    (``shared.ros2.odometry``). ``enable`` (std_msgs/msg/Bool, relative to the node:
    ``/vservo/enable``): true resumes servoing, false pauses it.

    ``simulate_robot``: also start vservo's simulated robot, which subscribes to
    ``cmd_vel`` and publishes ``image``, ``camera_info`` and ``odom`` over ROS 2 only, and
    follows only what its base can do: ``simulated_base`` ``differential`` ignores linear.y
    and angular.x/y, ``holonomic`` follows the planar twist (linear.x, linear.y, angular.z);
    ``auto``: the base ``[robot]`` describes.
    """

    enabled: bool = False
    distro: Literal["jazzy", "humble"] = "jazzy"
    domain_id: int = 0
    namespace: str = ""
    node_name: str = "vservo"
    router: str = ""
    cmd_vel: str = "cmd_vel"
    cmd_vel_stamped: bool = False
    frame_id: str = "base_link"
    camera_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    camera_rpy_rad: tuple[float, float, float] = OPTICAL_RPY
    servo_state: str = "servo_state"
    feature_error: str = "feature_error"
    image: str = "image_raw"
    camera_info: str = "camera_info"
    rectified: bool = False
    odom: str = "odom"
    enable: str = "~/enable"
    simulate_robot: bool = False
    simulated_base: Literal["auto", "differential", "holonomic"] = "auto"

    def __post_init__(self) -> None:
        try:
            Ros2Names(self.domain_id, self.namespace, self.node_name)
        except ValueError as exc:
            raise_at = "namespace" if "namespace" in str(exc) else "node_name"
            if "domain" in str(exc):
                raise_at = "domain_id"
            require(False, raise_at, str(exc))
        topics = ("cmd_vel", "servo_state", "feature_error", "image", "camera_info", "odom")
        for name in (*topics, "enable"):
            try:
                check_ros_name(getattr(self, name), name)
            except ValueError as exc:
                require(False, name, str(exc))
        require(bool(self.frame_id.strip()), "frame_id", "must not be empty")
        require(all(abs(v) <= 10 for v in self.camera_xyz_m), "camera_xyz_m", "within ±10 m")
        require(
            all(abs(v) <= 2 * math.pi for v in self.camera_rpy_rad), "camera_rpy_rad", "within ±2π"
        )

    def names(self, zid: str, node: str | None = None) -> Ros2Names:
        """The key expressions of the node ``node`` (default ``node_name``) of the session
        ``zid``."""
        return Ros2Names(self.domain_id, self.namespace, node or self.node_name, zid)
