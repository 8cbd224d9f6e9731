"""``vservo export RUN.rrd --mcap OUT.mcap``: a recording as a ROS 2-profile MCAP file
(``ros2msg`` schemas, CDR messages) that Foxglove, Lichtblick, ``ros2 bag info`` and
``rerun mcap convert`` open.

Per recorded frame, stamped with the recording's time of that frame: the camera image
(sensor_msgs/msg/Image, rgb8) and its camera_info, the command as ``cmd_vel``
(geometry_msgs/msg/Twist in the base frame, as the ROS 2 bridge sends it), the robot's pose
(geometry_msgs/msg/PoseStamped in the frame ``goal``, where the simulator recorded it: a
planar robot's camera ground pose in REP-103 axes; an arm's camera pose cdMc, ``goal`` being
the desired camera's optical frame), an arm's ``joint_states`` (sensor_msgs/msg/JointState,
the URDF's joint names) and the servo state (diagnostic_msgs/msg/DiagnosticStatus). Topic
names are the scenario's ``[ros2]`` ones.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

import numpy as np
from mcap.writer import CompressionType, Writer

from vservo.shared.config import ConfigError, Scenario, scenario_from_toml
from vservo.shared.geometry.lens import Lens
from vservo.shared.keys import Ros2Names
from vservo.shared.messages import ServoError
from vservo.shared.recording import RecordingError, read_run
from vservo.shared.recording import entities as E
from vservo.shared.ros2 import convert
from vservo.shared.ros2.wire import (
    CAMERA_INFO,
    DIAGNOSTIC,
    IMAGE,
    JOINT_STATE,
    POSE_STAMPED,
    TWIST,
    RosType,
)
from vservo.shared.sim.urdf import arm_joints

CAMERA_FRAME = "camera_optical_frame"
POSE_FRAME = "goal"
POSE_TOPIC = "pose"
JOINTS_TOPIC = "joint_states"


class ExportError(RuntimeError):
    """A recording that cannot be exported, with the reason."""


class _Mcap:
    """An MCAP writer with one channel per topic, registered on first use."""

    def __init__(self, stream: Any) -> None:
        self._writer = Writer(stream, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library="vservo")
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._seq: dict[str, int] = {}
        self.counts: dict[str, int] = {}

    def write(self, topic: str, ros_type: RosType, msg: Any, ns: int) -> None:
        if ros_type.name not in self._schemas:
            self._schemas[ros_type.name] = self._writer.register_schema(
                name=ros_type.name, encoding="ros2msg", data=ros_type.msgdef.encode()
            )
        if topic not in self._channels:
            self._channels[topic] = self._writer.register_channel(
                topic=topic, message_encoding="cdr", schema_id=self._schemas[ros_type.name]
            )
        self._seq[topic] = self._seq.get(topic, 0) + 1
        self._writer.add_message(
            channel_id=self._channels[topic],
            log_time=ns,
            publish_time=ns,
            data=ros_type.serialize(msg),
            sequence=self._seq[topic],
        )
        self.counts[topic] = self.counts.get(topic, 0) + 1

    def finish(self) -> None:
        self._writer.finish()


def export_mcap(recording: str | Path, out: str | Path) -> dict[str, int]:
    """Write ``recording`` to the MCAP file ``out``; return the messages per topic. Raises
    ``ExportError`` for a recording that cannot be read or holds no scenario."""
    try:
        run = read_run(recording)
    except RecordingError as exc:
        raise ExportError(str(exc)) from None
    if not run.scenario_toml:
        raise ExportError(f"{recording}: holds no scenario (not a vservo recording)")
    try:
        sc: Scenario = scenario_from_toml(run.scenario_toml)
    except ConfigError as exc:
        raise ExportError(str(exc)) from None
    names = Ros2Names(sc.ros2.domain_id, sc.ros2.namespace, sc.ros2.node_name)
    topic = {
        t: names.qualified(getattr(sc.ros2, t))
        for t in ("image", "camera_info", "cmd_vel", "servo_state")
    }
    camera = convert.camera_frame(sc.ros2)
    command_names = E.COMMAND_NAMES[sc.robot.command_model]
    frames = sorted(set(run.images) | set(run.series.get(E.MEAN_PX, {})))
    lens = run.lens or Lens.of_config(sc.camera)  # the camera the images came from
    tmp = Path(out).with_suffix(".mcap.partial")
    with open(tmp, "wb") as stream:
        mcap = _Mcap(stream)
        for frame in frames:
            ns = int(round(run.stamps.get(frame, frame * sc.run.dt_s) * 1e9))
            if (pixels := run.images.get(frame)) is not None:
                mcap.write(
                    topic["image"], IMAGE, convert.image_message(pixels, CAMERA_FRAME, ns), ns
                )
                info = convert.camera_info_message(lens, CAMERA_FRAME, ns)
                mcap.write(topic["camera_info"], CAMERA_INFO, info, ns)
            if all(frame in run.series.get(E.command(n), {}) for n in command_names):
                values = np.array([run.value(E.command(n), frame) for n in command_names])
                twist = convert.twist_message(
                    *convert.base_twist(sc.robot.command_model, values, camera),
                    stamped=False,
                    frame_id=sc.ros2.frame_id,
                )
                mcap.write(topic["cmd_vel"], TWIST, twist, ns)
            if frame in run.series.get(E.pose(E.pose_names(6 if run.arm else 3)[0]), {}):
                state = run.state(frame, sc.run.mode, sc.run.dt_s)
                pose = convert.pose_message(state.pose, POSE_FRAME, ns)
                mcap.write(names.qualified(POSE_TOPIC), POSE_STAMPED, pose, ns)
                if state.joints is not None and state.joint_velocities is not None:  # an arm
                    joints = convert.joint_state_message(
                        arm_joints()[0], state.joints, state.joint_velocities, ns
                    )
                    mcap.write(names.qualified(JOINTS_TOPIC), JOINT_STATE, joints, ns)
            if frame in run.series.get(E.MEAN_PX, {}):
                mcap.write(topic["servo_state"], DIAGNOSTIC, _servo_state(run, frame, sc), ns)
        mcap.finish()
    tmp.replace(out)
    return mcap.counts


def _servo_state(run: Any, frame: int, sc: Scenario) -> Any:
    mean_px = run.value(E.MEAN_PX, frame)
    n = int(run.value(E.N_FEATURES, frame))
    err = ServoError(
        seq=frame,
        stamp=0.0,
        error=np.zeros(0),
        error_norm=run.value(E.ERROR_NORM, frame),
        mean_px=mean_px,
        n_features=n,
        converged=mean_px < sc.control.convergence_px and n > 0,
        status="ok" if n >= sc.control.min_features else "lost",
        gain=run.value(E.GAIN, frame),
    )
    return convert.servo_state_message(err, sc.ros2.node_name)


def cmd_export(args: argparse.Namespace) -> int:
    try:
        counts = export_mcap(args.recording, args.mcap)
    except (ExportError, OSError) as exc:
        print(f"vservo export: {exc}", file=sys.stderr)
        return 1
    print(f"wrote {args.mcap}")
    for name, n in sorted(counts.items()):
        print(f"  {name:28s} {n:6d} messages")
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("export", help="a recording as a ROS 2 MCAP file")
    p.add_argument("recording", help="the .rrd file (its later segments are read too)")
    p.add_argument("--mcap", required=True, help="the .mcap file to write")
    p.set_defaults(func=cmd_export)
