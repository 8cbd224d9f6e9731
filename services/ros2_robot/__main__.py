"""A simulated ROS 2 robot: the scenario's robot and camera behind ROS 2 topics only, as a
real robot's driver would offer them. It subscribes to ``cmd_vel`` (Twist or TwistStamped)
and follows only what its base can do (``shared.sim.robot.simulated_base``: a differential
base ignores linear.y), ticks in real time at ``run.rate_hz`` by the rules of
``shared.sim.ticking.RealTime`` (a command older than ``run.stale_command_s`` stops it), and
publishes each tick's rendered, perturbed view as ``image_raw`` (rgb8, through the lens the
camera really has) with ``camera_info`` (the lens ``[camera]`` declares), and a planar base's
``odom`` as a base driver does (nav_msgs/Odometry: base_link in ``odom``, whose origin is the
base at its goal, REP-103 axes; the twist in base_link)."""

from __future__ import annotations

import time

import numpy as np

from vservo.shared.geometry.kinematics import base_pose
from vservo.shared.geometry.lens import Lens
from vservo.shared.ros2 import convert
from vservo.shared.ros2.node import Input, Ros2Node
from vservo.shared.ros2.wire import CAMERA_INFO, IMAGE, ODOMETRY, SENSOR_QOS, TWIST, TWIST_STAMPED
from vservo.shared.runtime import Service, service_main
from vservo.shared.sim.camera import FrameNoise, perturb
from vservo.shared.sim.robot import make_robot, simulated_base
from vservo.shared.sim.scene import Scene
from vservo.shared.sim.ticking import RealTime

CAMERA_FRAME = "camera_optical_frame"


def loop(svc: Service) -> None:
    sc = simulated_base(svc.require_scenario())
    cfg, model = sc.ros2, sc.robot.command_model
    node = Ros2Node.of(svc.join(cfg.router), cfg, "sim_robot")
    camera = convert.camera_frame(cfg)
    robot, dt = make_robot(sc), 1.0 / sc.run.rate_hz
    lens = Lens.of_config(sc.camera)

    def command(msg: object) -> np.ndarray:
        return robot.twist_for(model, convert.command_values(model, *convert.twist_of(msg), camera))

    twist_type = TWIST_STAMPED if cfg.cmd_vel_stamped else TWIST
    commands = node.subscribe({cfg.cmd_vel: Input(twist_type, command)}, depth=16)
    image_pub = node.publisher(cfg.image, IMAGE, SENSOR_QOS)
    info_pub = node.publisher(cfg.camera_info, CAMERA_INFO, SENSOR_QOS)
    odom_pub = node.publisher(cfg.odom, ODOMETRY) if model != "camera6" else None
    shape = (sc.camera.height, sc.camera.width, 3)
    with Scene(sc) as scene, FrameNoise(sc.seed, sc.perturbations, shape) as noise:
        svc.ready()

        def publish(twist: np.ndarray) -> None:
            rgb, _ = scene.render_state(robot.pose, robot.reading()["joints"])
            rgb = perturb(rgb, sc.perturbations, noise.take(svc.seq))
            ns = time.time_ns()
            info_pub.put(convert.camera_info_message(lens, CAMERA_FRAME, ns))
            image_pub.put(convert.image_message(rgb, CAMERA_FRAME, ns))
            if odom_pub is not None:  # the camera's twist moved to the base, as the base drove
                lin, ang = convert.base_twist("planar3", twist, camera)
                pose = base_pose(robot.pose, *cfg.camera_xyz_m[:2])
                odom_pub.put(convert.odometry_message(pose, lin, ang, "odom", cfg.frame_id))
            svc.counters["published"] += 1

        zero = np.zeros(len(robot.limits))
        publish(zero)
        ticker = RealTime(dt, sc.run.stale_command_s, zero)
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
