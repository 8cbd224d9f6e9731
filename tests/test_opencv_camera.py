"""A camera that is not ROS: a video file (written by OpenCV's own FFmpeg writer, as a webcam
recording would be) through OpenCV's VideoCapture, with its calibration in ROS's
camera_calibration format; what a real device that cannot be opened or stops delivering
does to the stack."""

from __future__ import annotations

import subprocess
import sys
import threading
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import REPO, wait_for
from tests.test_lens import _ros_yaml
from vservo.deploy.processes import free_port
from vservo.deploy.status import query_status
from vservo.shared.bus import Bus, BusConfig
from vservo.shared.config import Scenario
from vservo.shared.devices.video import DeviceError, Frame, VideoSource
from vservo.shared.geometry.lens import Lens
from vservo.shared.messages import Matches, ServoError
from vservo.shared.sim.scene import Scene

WIDE = [-0.2, 0.04, 0.0, 0.0, 0.0]
FPS = 10.0


@pytest.fixture(scope="module")
def robot_files(tmp_path_factory: pytest.TempPathFactory) -> dict[str, Path]:
    """A webcam's recording of the target (MJPG, 10 fps, a wide-angle lens), its calibration
    file, the goal image it was taken for, and a scenario that names them."""
    folder = tmp_path_factory.mktemp("webcam")
    sc = Scenario("view").with_overrides(camera={"renderer": "tiny", "distortion": WIDE})
    video = folder / "webcam.avi"
    writer = cv2.VideoWriter(str(video), cv2.VideoWriter.fourcc(*"MJPG"), FPS, (640, 480))
    assert writer.isOpened()
    with Scene(sc) as scene:
        goal = scene.render_goal()[1]
        cv2.imwrite(str(folder / "goal.png"), cv2.cvtColor(goal, cv2.COLOR_RGB2BGR))
        for k in range(120):  # 12 s: the robot 5 cm beside its goal, swaying
            view = scene.render(np.array([0.05 + 0.002 * np.sin(k / 5), 0.0, 0.02]))[0]
            writer.write(cv2.cvtColor(view, cv2.COLOR_RGB2BGR))
    writer.release()
    lens = Lens.of_config(sc.camera)
    (folder / "ost.yaml").write_text(_ros_yaml(lens))
    scenario = folder / "webcam.toml"
    scenario.write_text(
        'name = "webcam"\n[camera]\nsource = "opencv"\ndevice = "webcam.avi"\n'
        'calibration = "ost.yaml"\n[features]\nreference_image = "goal.png"\n'
        '[run]\nmode = "realtime"\n[recording]\nimages = "jpeg"\n'
    )
    return {"video": video, "scenario": scenario, "folder": folder}


@pytest.mark.slow
def test_a_video_file_plays_at_its_frame_rate_and_its_end_is_a_clear_error(
    robot_files: dict[str, Path],
) -> None:
    got: list[Frame] = []
    with VideoSource(str(robot_files["video"]), 640, 480, got.append) as video:
        assert video.file and video.period_s == pytest.approx(1 / FPS)
        assert wait_for(lambda: video.error is not None, 30.0), "the video never ended"
        with pytest.raises(DeviceError, match="the video file ended"):
            video.check()
    assert [f.index for f in got] == list(range(120))
    assert got[0].pixels.shape == (480, 640, 3) and got[0].pixels.dtype == np.uint8
    span = got[-1].stamp - got[0].stamp  # played as a camera gives it, not as fast as read
    assert span >= 119 / FPS * 0.9, span
    with pytest.raises(DeviceError, match="gives 640×480 frames; the camera's calibration is"):
        VideoSource(str(robot_files["video"]), 320, 240, got.append)
    with pytest.raises(DeviceError, match="'/dev/video97' cannot be opened"):
        VideoSource("/dev/video97", 640, 480, got.append)


@pytest.mark.slow
def test_capture_takes_the_goal_image_from_the_device_and_prints_its_calibration(
    robot_files: dict[str, Path], tmp_path: Path
) -> None:
    out = tmp_path / "goal.png"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "vservo.deploy.cli",
            "capture",
            str(out),
            "--scenario",
            str(robot_files["scenario"]),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=120,
        stdin=subprocess.DEVNULL,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "from camera.device webcam.avi" in r.stdout, r.stdout
    assert 'distortion_model = "plumb_bob"' in r.stdout and "distortion = [-0.2, 0.04" in r.stdout
    image = cv2.imread(str(out))
    assert image is not None and image.shape == (480, 640, 3)


@pytest.mark.slow
def test_the_stack_servoes_from_the_device_holds_paused_and_stops_when_it_ends(
    robot_files: dict[str, Path], tmp_path: Path
) -> None:
    """``vservo up`` on a camera that is not ROS: the images carry the calibration's lens,
    the features are undistorted (the homography holds), servoing starts paused (a real
    camera), and when the camera stops delivering the stack stops with the reason — no
    restart reopens the device."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vservo.deploy.cli",
            "up",
            "--scenario",
            str(robot_files["scenario"]),
            "--endpoint",
            endpoint,
            "--robot",
            "webcam",
            "--record",
            str(tmp_path / "run.rrd"),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(up.stdout or []), daemon=True).start()
    try:
        assert wait_for(lambda: query_status("webcam", endpoint, timeout=1.0), 60.0, 0.3), lines
        with Bus(BusConfig(robot="webcam", connect=(endpoint,))) as bus:
            matches = bus.subscribe({bus.keys.matches: Matches}, depth=64)
            errors = bus.subscribe({bus.keys.servo_error: ServoError}, depth=64)
            m = matches.get(90.0)
            assert m is not None, "".join(lines)
            np.testing.assert_allclose(m.camera_matrix[0, 0], 600.0)
            assert m.homography is not None and m.inlier.sum() >= 50, m.inlier.sum()
            err = errors.get(30.0)
            assert err is not None and err.servo == "paused", err
            code = up.wait(timeout=60)
    finally:
        if up.poll() is None:
            up.kill()
            up.wait()
    told = "".join(lines)
    assert code == 1, told
    assert "opencv_camera refused the configuration: camera.device" in told, told
    assert "webcam.avi': the video file ended" in told, told
    assert "restarting opencv_camera" not in told
