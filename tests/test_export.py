"""``vservo export RUN.rrd --mcap OUT.mcap``: the file is read back by readers that are not
ours — mcap's own reader with mcap-ros2-support's CDR decoder, and rerun's MCAP importer
(``rerun mcap check`` and ``rerun mcap convert``) — and says what the recording says."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from tests.conftest import PINHOLE, REPO
from vservo.deploy.catalogue import load_scenario
from vservo.shared.config import scenario_from_toml
from vservo.shared.geometry.frames import Frame
from vservo.shared.geometry.lens import Lens
from vservo.shared.messages import Command, Image, ServoError, State
from vservo.shared.recording import entities as E
from vservo.shared.recording import read_run
from vservo.shared.recording.reader import _decode_image, _read
from vservo.shared.recording.writer import RunRecording
from vservo.shared.ros2 import convert

GOLDEN = REPO / "tests" / "data" / "golden.rrd"


def _export(tmp_path: Path, recording: Path = GOLDEN) -> Path:
    out = tmp_path / f"{recording.stem}.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "vservo.deploy.cli", "export", str(recording), "--mcap", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        stdin=subprocess.DEVNULL,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    return out


@pytest.mark.slow
def test_the_mcap_file_says_what_the_recording_says(tmp_path: Path) -> None:
    out = _export(tmp_path)
    run = read_run(GOLDEN)
    assert run.scenario_toml is not None
    sc = scenario_from_toml(run.scenario_toml)
    with open(out, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None
        assert reader.get_header().profile == "ros2"
        schemas = {s.name: s.encoding for s in summary.schemas.values()}
        assert schemas == {
            "sensor_msgs/msg/Image": "ros2msg",
            "sensor_msgs/msg/CameraInfo": "ros2msg",
            "geometry_msgs/msg/Twist": "ros2msg",
            "geometry_msgs/msg/PoseStamped": "ros2msg",
            "diagnostic_msgs/msg/DiagnosticStatus": "ros2msg",
        }
        by_topic: dict[str, list] = {}
        for _, channel, message, decoded in reader.iter_decoded_messages():
            assert channel.message_encoding == "cdr"
            by_topic.setdefault(channel.topic, []).append((message.log_time, decoded))
    frames = run.frames
    assert {t: len(v) for t, v in by_topic.items()} == {
        t: len(frames) for t in ("/image_raw", "/camera_info", "/cmd_vel", "/pose", "/servo_state")
    }
    camera = Frame.from_xyz_rpy(sc.ros2.camera_xyz_m, sc.ros2.camera_rpy_rad)
    names = E.COMMAND_NAMES[sc.robot.model]
    for k, frame in enumerate(frames):
        stamp_ns = round(run.stamps[frame] * 1e9)
        t, img = by_topic["/image_raw"][k]
        assert t == stamp_ns and img.header.stamp.sec * 10**9 + img.header.stamp.nanosec == t
        pixels = np.frombuffer(bytes(img.data), np.uint8).reshape(img.height, img.width, 3)
        np.testing.assert_array_equal(pixels, run.images[frame])
        _, info = by_topic["/camera_info"][k]
        assert convert.lens_of_camera_info(info) == Lens.of_config(sc.camera)
        _, twist = by_topic["/cmd_vel"][k]
        values = np.array([run.value(E.command(n), frame) for n in names])
        lin, ang = convert.base_twist(sc.robot.model, values, camera)
        np.testing.assert_allclose(
            [twist.linear.x, twist.linear.y, twist.angular.z], [lin[0], lin[1], ang[2]], atol=1e-12
        )
        _, pose = by_topic["/pose"][k]
        assert pose.header.frame_id == "goal"
        np.testing.assert_allclose(convert.planar_pose_of(pose), run.pose(frame), atol=1e-12)
        _, state = by_topic["/servo_state"][k]
        kv = {v.key: v.value for v in state.values}
        assert float(kv["mean_error_px"]) == round(run.value(E.MEAN_PX, frame), 4)
    last = {v.key: v.value for v in by_topic["/servo_state"][-1][1].values}
    assert (last["status"], last["converged"]) == ("ok", "false")  # 15 px after 15 frames


@pytest.mark.slow
def test_rerun_checks_and_imports_the_mcap_file(tmp_path: Path) -> None:
    out = _export(tmp_path)
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent))
    assert rerun, "rerun's command line comes with rerun-sdk"
    check = subprocess.run([rerun, "mcap", "check", str(out)], capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr
    back = tmp_path / "back.rrd"
    conv = subprocess.run(
        [rerun, "mcap", "convert", str(out), "-o", str(back)],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert conv.returncode == 0, conv.stdout + conv.stderr
    chunks, _ = _read(back)
    images = []
    for c in chunks:
        if str(c.entity_path) == "/image_raw":
            batch = c.to_record_batch()
            if "Image:buffer" in batch.schema.names:
                images += [_decode_image(batch, row) for row in range(batch.num_rows)]
    run = read_run(GOLDEN)
    assert len(images) == len(run.frames)
    np.testing.assert_array_equal(images[0], run.images[run.frames[0]])


@pytest.mark.slow
def test_a_file_that_is_not_a_recording_is_refused_clearly(tmp_path: Path) -> None:
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a recording")
    out = tmp_path / "o.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "vservo.deploy.cli", "export", str(bad), "--mcap", str(out)],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=60,
        stdin=subprocess.DEVNULL,
    )
    assert r.returncode == 1 and "vservo export:" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o.mcap").exists()


def _decoded(path: Path) -> dict[str, list]:
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        by_topic: dict[str, list] = {}
        for _, channel, _, decoded in reader.iter_decoded_messages():
            by_topic.setdefault(channel.topic, []).append(decoded)
    return by_topic


@pytest.mark.slow
def test_an_arms_run_exports_its_camera_pose_and_joint_states(tmp_path: Path) -> None:
    """An arm's recording (written by the recorder's writer): ``/pose`` is cdMc with its
    rotation as a quaternion, ``/joint_states`` the URDF's joints, ``/cmd_vel`` the camera
    twist; decoded by mcap-ros2-support, rotations checked against OpenCV's Rodrigues."""
    sc = load_scenario("arm-visp-tutorial")
    rng = np.random.default_rng(8)
    rec = RunRecording(tmp_path / "arm.rrd", "arm-export", sc)
    sent = []
    for k in range(4):
        pose = np.concatenate([rng.uniform(-0.1, 0.1, 3), rng.uniform(-0.5, 0.5, 3)])
        q, dq, v = rng.uniform(-1, 1, 7), rng.uniform(-0.2, 0.2, 7), rng.uniform(-0.1, 0.1, 6)
        pixels = rng.integers(0, 256, (480, 640, 3), dtype=np.uint8)
        rec.log(
            State(seq=k, stamp=0.1 * k, pose=pose, twist=np.zeros(6), joints=q, joint_velocities=dq)
        )
        rec.log(Image(seq=k, stamp=0.1 * k, pose=pose, pixels=pixels, **PINHOLE))
        rec.log(Command(seq=k, stamp=0.1 * k, model="camera6", values=v))
        rec.log(ServoError(seq=k, stamp=0.1 * k, error=np.zeros(4), mean_px=1.0, status="ok"))
        sent.append((pose, q, dq, v))
    rec.close()
    by_topic = _decoded(_export(tmp_path, tmp_path / "arm.rrd"))
    assert {t: len(m) for t, m in by_topic.items() if t in ("/pose", "/joint_states")} == {
        "/pose": 4,
        "/joint_states": 4,
    }
    camera = Frame.from_xyz_rpy(sc.ros2.camera_xyz_m, sc.ros2.camera_rpy_rad)
    for (pose, q, dq, v), p, js, tw in zip(
        sent, by_topic["/pose"], by_topic["/joint_states"], by_topic["/cmd_vel"], strict=True
    ):
        assert p.header.frame_id == "goal"
        position, o = p.pose.position, p.pose.orientation
        np.testing.assert_allclose([position.x, position.y, position.z], pose[:3], atol=1e-12)
        x, y, z, w = o.x, o.y, o.z, o.w
        R = np.array(
            [
                [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
            ]
        )
        np.testing.assert_allclose(R, cv2.Rodrigues(pose[3:])[0], atol=1e-12)
        assert list(js.name) == [f"panda_joint{i}" for i in range(1, 8)]
        np.testing.assert_array_equal(js.position, q)
        np.testing.assert_array_equal(js.velocity, dq)
        lin, ang = convert.base_twist("camera6", v, camera)
        got = [tw.linear.x, tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y, tw.angular.z]
        np.testing.assert_allclose(got, [*lin, *ang], atol=1e-12)
