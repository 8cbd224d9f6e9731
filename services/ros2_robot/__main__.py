"""A simulated ROS 2 robot: the scenario's robot and camera behind ROS 2 topics only, as a
real robot's driver would offer them. It subscribes to ``cmd_vel`` (Twist or TwistStamped in
the base frame), ticks in real time at ``run.rate_hz`` by the rules of
``shared.sim.ticking.RealTime`` (a command older than ``run.stale_command_s`` stops it), and
publishes each tick's rendered, perturbed view as ``image_raw`` (rgb8) with ``camera_info``,
and its pose as ``odom`` (nav_msgs/Odometry of the frame ``camera_ground``, the camera's
ground pose: the goal at the origin of ``odom``, REP-103 axes, the camera's twist)."""

from __future__ import annotations

import time

import numpy as np

from shared.config.ros2 import OPTICAL_RPY
from shared.geometry.frames import Frame
from shared.ros2 import convert
from shared.ros2.node import Input, Ros2Node
from shared.ros2.wire import CAMERA_INFO, IMAGE, ODOMETRY, SENSOR_QOS, TWIST, TWIST_STAMPED
from shared.runtime import Service, service_main
from shared.sim.camera import FrameNoise, perturb
from shared.sim.robot import Robot
from shared.sim.scene import Scene
from shared.sim.ticking import RealTime

CAMERA_FRAME = "camera_optical_frame"
GROUND = Frame.from_xyz_rpy((0.0, 0.0, 0.0), OPTICAL_RPY)  # optical axes → REP-103 ground axes


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    cfg, model = sc.ros2, sc.robot.model
    node = Ros2Node.of(svc.join(cfg.router), cfg, "sim_robot")
    camera = convert.camera_frame(cfg)
    robot = Robot(sc.robot, np.array([sc.start.x_m, sc.start.z_m, sc.start.theta_rad]))
    dt = 1.0 / sc.run.rate_hz

    def command(msg: object) -> np.ndarray:
        return robot.twist_for(model, convert.command_values(model, *convert.twist_of(msg), camera))

    twist_type = TWIST_STAMPED if cfg.cmd_vel_stamped else TWIST
    commands = node.subscribe({cfg.cmd_vel: Input(twist_type, command)}, depth=16)
    image_pub = node.publisher(cfg.image, IMAGE, SENSOR_QOS)
    info_pub = node.publisher(cfg.camera_info, CAMERA_INFO, SENSOR_QOS)
    odom_pub = node.publisher(cfg.odom, ODOMETRY)
    shape = (sc.camera.height, sc.camera.width, 3)
    with Scene(sc) as scene, FrameNoise(sc.seed, sc.perturbations, shape) as noise:
        svc.ready()

        def publish(twist: np.ndarray) -> None:
            rgb, _ = scene.render(robot.pose)
            rgb = perturb(rgb, sc.perturbations, noise.take(svc.seq))
            ns = time.time_ns()
            info_pub.put(convert.camera_info_message(sc.camera, CAMERA_FRAME, ns))
            image_pub.put(convert.image_message(rgb, CAMERA_FRAME, ns))
            lin, ang = convert.base_twist("planar3", twist, GROUND)  # the camera's own twist
            odom_pub.put(convert.odometry_message(robot.pose, lin, ang, "odom", "camera_ground"))
            svc.counters["published"] += 1

        publish(np.zeros(3))
        ticker = RealTime(dt, sc.run.stale_command_s, np.zeros(3))
        for sample in svc.each(commands, ticker.timeout):
            if sample is not None:
                ticker.hold(sample.value, 0.0)
            if (tick := ticker.tick()) is not None:
                if not tick[1]:
                    svc.counters["stale_ticks"] += 1
                robot.step(tick[0], dt)
                svc.seq += 1
                publish(tick[0])


if __name__ == "__main__":
    service_main("ros2_robot", loop)
