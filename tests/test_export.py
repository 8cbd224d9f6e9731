"""``vservo export RUN.rrd --mcap OUT.mcap``: the file is read back by readers that are not
ours — mcap's own reader with mcap-ros2-support's CDR decoder, and rerun's MCAP importer
(``rerun mcap check`` and ``rerun mcap convert``) — and says what the recording says."""

from __future__ import annotations

import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from shared.config import scenario_from_toml
from shared.geometry.frames import Frame
from shared.recording import entities as E
from shared.recording import read_run
from shared.recording.reader import _decode_image, _read
from shared.ros2 import convert
from tests.conftest import REPO

GOLDEN = REPO / "tests" / "data" / "golden.rrd"


def _export(tmp_path: Path) -> Path:
    out = tmp_path / "golden.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "export", str(GOLDEN), "--mcap", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=120, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert r.returncode == 0, r.stdout + r.stderr
    return out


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
            "sensor_msgs/msg/Image": "ros2msg", "sensor_msgs/msg/CameraInfo": "ros2msg",
            "geometry_msgs/msg/Twist": "ros2msg", "geometry_msgs/msg/PoseStamped": "ros2msg",
            "diagnostic_msgs/msg/DiagnosticStatus": "ros2msg",
        }  # fmt: skip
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
        assert convert.camera_info_mismatch(info, sc.camera) is None
        _, twist = by_topic["/cmd_vel"][k]
        values = np.array([run.value(E.command(n), frame) for n in names])
        lin, ang = convert.base_twist(sc.robot.model, values, camera)
        np.testing.assert_allclose([twist.linear.x, twist.linear.y, twist.angular.z],
                                   [lin[0], lin[1], ang[2]], atol=1e-12)  # fmt: skip
        _, pose = by_topic["/pose"][k]
        assert pose.header.frame_id == "goal"
        np.testing.assert_allclose(convert.planar_pose_of(pose), run.pose(frame), atol=1e-12)
        _, state = by_topic["/servo_state"][k]
        kv = {v.key: v.value for v in state.values}
        assert float(kv["mean_error_px"]) == round(run.value(E.MEAN_PX, frame), 4)
    last = {v.key: v.value for v in by_topic["/servo_state"][-1][1].values}
    assert (last["status"], last["converged"]) == ("ok", "false")  # 13 px after 16 frames


def test_rerun_checks_and_imports_the_mcap_file(tmp_path: Path) -> None:
    out = _export(tmp_path)
    rerun = shutil.which("rerun", path=str(Path(sys.executable).parent))
    assert rerun, "rerun's command line comes with rerun-sdk"
    check = subprocess.run([rerun, "mcap", "check", str(out)], capture_output=True, text=True)
    assert check.returncode == 0, check.stdout + check.stderr
    back = tmp_path / "back.rrd"
    conv = subprocess.run([rerun, "mcap", "convert", str(out), "-o", str(back)],
                          capture_output=True, text=True, timeout=120)  # fmt: skip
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


def test_a_file_that_is_not_a_recording_is_refused_clearly(tmp_path: Path) -> None:
    bad = tmp_path / "bad.rrd"
    bad.write_bytes(b"not a recording")
    out = tmp_path / "o.mcap"
    r = subprocess.run(
        [sys.executable, "-m", "deploy.cli", "export", str(bad), "--mcap", str(out)],
        cwd=REPO, capture_output=True, text=True, timeout=60, stdin=subprocess.DEVNULL,
    )  # fmt: skip
    assert r.returncode == 1 and "vservo export:" in r.stderr and "Traceback" not in r.stderr
    assert not (tmp_path / "o.mcap").exists()
