"""The lens models against OpenCV's own implementation, the calibration files ROS's
camera_calibration and OpenCV write, and camera_info of each distortion model."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from rosbags.typesys import Stores, get_typestore

from vservo.shared.config import CameraConfig, ConfigError, Scenario
from vservo.shared.config.calibration import read_calibration
from vservo.shared.geometry.lens import Lens
from vservo.shared.ros2 import convert
from vservo.shared.ros2.wire import Ros2Error

K = np.array([[600.0, 0.0, 319.5], [0.0, 610.0, 241.0], [0.0, 0.0, 1.0]])
LENSES = {
    "mild webcam": ("plumb_bob", [-0.08, 0.0, 0.0, 0.0, 0.0]),
    "wide angle": ("plumb_bob", [-0.25, 0.06, 0.001, -0.0015, -0.005]),
    "rational": ("rational_polynomial", [-0.3, 0.1, 0.001, 0.001, 0.0, 0.05, 0.0, 0.01]),
    "fisheye": ("equidistant", [0.05, -0.01, 0.002, -0.0005]),
}
TS: Any = get_typestore(Stores.ROS2_JAZZY)


def _lens(name: str) -> Lens:
    model, d = LENSES[name]
    return Lens(K, 640, 480, model, np.array(d))  # type: ignore[arg-type]


def _opencv_distort(lens: Lens, xy: np.ndarray) -> np.ndarray:
    """OpenCV's projection of normalised ideal points: the reference implementation."""
    if lens.fisheye:
        return cv2.fisheye.distortPoints(xy.reshape(-1, 1, 2), lens.K, lens.coefficients)[:, 0]
    points = np.column_stack([xy, np.ones(len(xy))])
    uv, _ = cv2.projectPoints(points, np.zeros(3), np.zeros(3), lens.K, lens.coefficients)
    return uv.reshape(-1, 2)


@pytest.mark.parametrize("name", sorted(LENSES))
def test_every_lens_model_distorts_as_opencv_and_undistorts_its_whole_image(name: str) -> None:
    lens = _lens(name)
    rng = np.random.default_rng(3)
    xy = rng.uniform(-0.55, 0.55, (2000, 2))
    np.testing.assert_allclose(lens.distort_normalised(xy), _opencv_distort(lens, xy), atol=1e-9)
    # every pixel of the image, corners included, back to where the lens put it
    v, u = np.mgrid[0:480:7, 0:640:7]
    raw = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
    raw = np.vstack([raw, [[0, 0], [639, 0], [639, 479], [0, 479]]])
    ideal = lens.undistort(raw)
    assert np.all(np.isfinite(ideal))
    np.testing.assert_allclose(lens.distort(ideal), raw, atol=1e-6)
    # a barrel lens sees more than a pinhole of the same K: corners move outwards
    if lens.coefficients[0] < 0:
        assert np.all(np.abs(ideal[-4:] - K[:2, 2]) > np.abs(raw[-4:] - K[:2, 2]))


def test_a_pixel_past_the_fold_of_a_strong_lens_is_refused_not_misplaced() -> None:
    """k1 = −0.6: r·(1 + k1·r²) peaks at r = 0.745 (0.50 distorted); a corner at 0.67 has no
    inverse, and the iteration would otherwise land on a wrong point."""
    lens = Lens(K, 640, 480, "plumb_bob", np.array([-0.6, 0.0, 0.0, 0.0, 0.0]))
    out = lens.undistort(np.array([[0.0, 0.0], [319.5, 241.0], [639.0, 479.0], [100.0, 100.0]]))
    assert np.isnan(out[0]).all() and np.isnan(out[2]).all()
    np.testing.assert_allclose(out[1], [319.5, 241.0])
    assert np.isfinite(out[3]).all()
    np.testing.assert_allclose(lens.distort(out[3:]), [[100.0, 100.0]], atol=1e-6)


def test_a_lens_is_compared_by_what_it_does() -> None:
    a = Lens(K, 640, 480, "plumb_bob", np.zeros(5))
    b = Lens(K, 640, 480, "rational_polynomial", np.zeros(8))
    assert a == b == Lens(K, 640, 480) and not a.distorted and hash(a) == hash(b)
    four = Lens(K, 640, 480, "plumb_bob", np.array([-0.1, 0.01, 0.0, 0.0]))
    assert four == Lens(K, 640, 480, "plumb_bob", np.array([-0.1, 0.01, 0.0, 0.0, 0.0]))
    assert four != a and four != dataclasses.replace(four, width=320)
    with pytest.raises(ValueError, match="equidistant takes 4 coefficients, got 5"):
        Lens(K, 640, 480, "equidistant", np.zeros(5))
    with pytest.raises(ValueError, match="positive focal lengths"):
        Lens(np.diag([0.0, 1.0, 1.0]), 640, 480)


# --------------------------------------------------------------- calibration files
def _ros_yaml(lens: Lens, with_model: bool = True) -> str:
    """A calibration as ROS's camera_calibration writes it (ost.yaml)."""
    K, d = lens.K, lens.coefficients

    def row(values: np.ndarray) -> str:
        return "[" + ", ".join(f"{v:.8f}" for v in values) + "]"

    p = np.hstack([K, np.zeros((3, 1))])
    model = f"distortion_model: {lens.model}\n" if with_model else ""
    return (
        f"image_width: {lens.width}\nimage_height: {lens.height}\ncamera_name: narrow_stereo\n"
        f"camera_matrix:\n  rows: 3\n  cols: 3\n  data: {row(K.ravel())}\n{model}"
        f"distortion_coefficients:\n  rows: 1\n  cols: {len(d)}\n  data: {row(d)}\n"
        f"rectification_matrix:\n  rows: 3\n  cols: 3\n  data: {row(np.eye(3).ravel())}\n"
        f"projection_matrix:\n  rows: 3\n  cols: 4\n  data: {row(p.ravel())}\n"
    )


def _opencv_yaml(path: Path, lens: Lens) -> None:
    """A calibration as OpenCV's own FileStorage writes it (the calibration sample's keys)."""
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", lens.width)
    fs.write("image_height", lens.height)
    fs.write("camera_matrix", lens.K)
    fs.write("distortion_coefficients", lens.coefficients.reshape(1, -1))
    if lens.fisheye:
        fs.write("fisheye_model", 1)
    fs.release()


@pytest.mark.parametrize("name", sorted(LENSES))
@pytest.mark.parametrize("writer", ["ros", "opencv"])
def test_a_calibration_file_gives_the_scenario_its_camera(
    tmp_path: Path, name: str, writer: str
) -> None:
    lens = _lens(name)
    path = tmp_path / "ost.yaml"
    if writer == "ros":
        path.write_text(_ros_yaml(lens))
    else:
        _opencv_yaml(path, lens)
        assert path.read_text().startswith("%YAML") and "!!opencv-matrix" in path.read_text()
    scenario = tmp_path / "robot.toml"
    scenario.write_text('name = "r"\n[camera]\ncalibration = "ost.yaml"\n')
    from vservo.shared.config import load_scenario

    sc = load_scenario(scenario)
    assert Lens.of_config(sc.camera) == lens and sc.camera.calibration == ""
    assert dict(read_calibration(path))["distortion_model"] == lens.model


def test_an_old_ros_calibration_without_a_model_is_plumb_bob_and_bad_files_say_why(
    tmp_path: Path,
) -> None:
    lens = _lens("wide angle")
    path = tmp_path / "old.yaml"
    path.write_text(_ros_yaml(lens, with_model=False))
    assert read_calibration(path)["distortion_model"] == "plumb_bob"
    scenario = tmp_path / "s.toml"
    for text, why in (
        ("image_width: 640\n", "no image_height"),
        ("[1, 2", "not valid YAML"),
        (
            _ros_yaml(lens).replace(
                "rows: 3\n  cols: 3\n  data: [600", "rows: 2\n  cols: 3\n  data: [600", 1
            ),
            "camera_matrix: 9 numbers for 2×3",
        ),
        (
            _ros_yaml(lens)
            .replace("cols: 5", "cols: 3")
            .replace(
                "data: [-0.25000000, 0.06000000, 0.00100000, -0.00150000, -0.00500000]",
                "data: [-0.25, 0.06, 0.001]",
            ),
            "plumb_bob takes 4 or 5 coefficients, got 3",
        ),
    ):
        path.write_text(text)
        scenario.write_text('name = "r"\n[camera]\ncalibration = "old.yaml"\n')
        from vservo.shared.config import load_scenario

        with pytest.raises(ConfigError, match=why) as err:
            load_scenario(scenario)
        assert "camera.calibration" in str(err.value) and "old.yaml" in str(err.value)
    with pytest.raises(ConfigError, match="camera.calibration: no file"):
        Scenario("x", path=str(scenario)).with_overrides(camera={"calibration": "none.yaml"})


# --------------------------------------------------------------- camera_info
def _camera_info(lens: Lens, **fields: Any) -> Any:
    msg = convert.camera_info_message(lens, "camera")
    return dataclasses.replace(msg, **fields) if fields else msg


@pytest.mark.parametrize("name", sorted(LENSES))
def test_camera_info_of_every_model_decoded_by_rosbags_is_the_lens(name: str) -> None:
    lens = _lens(name)
    payload = bytes(TS.serialize_cdr(_camera_info(lens), "sensor_msgs/msg/CameraInfo"))
    msg = TS.deserialize_cdr(payload, "sensor_msgs/msg/CameraInfo")  # someone else's reader
    assert msg.distortion_model == lens.model and list(msg.d) == list(lens.coefficients)
    assert convert.lens_of_camera_info(msg) == lens


def test_a_rectified_topic_takes_p_and_no_distortion_and_bad_camera_info_is_refused() -> None:
    lens = _lens("wide angle")
    p = np.array([[580.0, 0.0, 320.0, 0.0], [0.0, 585.0, 240.0, 0.0], [0.0, 0.0, 1.0, 0.0]])
    rect = convert.lens_of_camera_info(_camera_info(lens, p=p.ravel()), rectified=True)
    assert not rect.distorted and np.array_equal(rect.K, p[:, :3])
    for fields, why in (
        ({"distortion_model": "fisheye"}, "unknown distortion model 'fisheye'"),
        ({"d": np.zeros(3) + 0.1}, "plumb_bob takes 4 or 5 coefficients, got 3"),
        ({"k": np.zeros(9)}, "positive focal lengths"),
        ({"width": 0}, "plausible camera"),
        ({"k": np.full(9, np.nan)}, "finite"),
    ):
        with pytest.raises(Ros2Error, match=why):
            convert.lens_of_camera_info(_camera_info(lens, **fields))


def test_the_first_camera_info_is_the_camera_and_a_change_is_refused() -> None:
    gate = convert.CameraInfoGate(None)
    first, other = _lens("wide angle"), _lens("mild webcam")
    assert gate.lens is None and not gate.accepted
    assert gate.offer(first) is None and gate.accepted and gate.lens == first
    assert gate.offer(first) is None
    why = gate.offer(other)
    assert why is not None and "changed during the run" in why and not gate.accepted
    assert gate.lens == first  # the run's camera stays the first
    assert gate.offer(first) is None and gate.accepted  # back to it: images go on
    assert CameraConfig(source="ros2").from_camera_info
    assert not CameraConfig(source="ros2", intrinsics="config").from_camera_info
