"""Conversions between ROS 2 messages (rosbags classes of ``shared.ros2.wire``) and vservo's
arrays and messages. Each checks its input and raises ``Ros2Error``: a sample that cannot be
converted is dropped and counted by the subscription that received it."""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from vservo.shared.config.ros2 import Ros2Config
from vservo.shared.geometry.frames import (
    Frame,
    planar_pose_rep103,
    thetau_quaternion,
    yaw_quaternion,
)
from vservo.shared.geometry.lens import Lens
from vservo.shared.messages import ServoError
from vservo.shared.ros2.wire import (
    CAMERA_INFO,
    DIAGNOSTIC,
    FLOAT64_ARRAY,
    IMAGE,
    JOINT_STATE,
    ODOMETRY,
    POSE_STAMPED,
    TWIST,
    TWIST_STAMPED,
    TYPESTORE,
    Ros2Error,
)

CHANNELS = {"rgb8": 3, "bgr8": 3, "mono8": 1}
MAX_SIDE = 8192
FOCAL_TOLERANCE = 0.005  # relative: a calibration's focal lengths agree to 0.5 %
CENTRE_TOLERANCE_PX = 1.0
DISTORTION_TOLERANCE = 1e-4


def _types(name: str) -> Any:
    return TYPESTORE.types[name]


def stamp(ns: int | None = None) -> Any:
    """A builtin_interfaces/Time of ``ns`` since the epoch (now when None)."""
    ns = time.time_ns() if ns is None else ns
    return _types("builtin_interfaces/msg/Time")(
        sec=ns // 1_000_000_000, nanosec=ns % 1_000_000_000
    )


def header(frame_id: str, ns: int | None = None) -> Any:
    return _types("std_msgs/msg/Header")(stamp=stamp(ns), frame_id=frame_id)


def stamp_s(msg_header: Any) -> float:
    """A header's time in seconds since the epoch."""
    return float(msg_header.stamp.sec) + float(msg_header.stamp.nanosec) * 1e-9


# ----------------------------------------------------------------------------- images
def image_pixels(msg: Any) -> np.ndarray:
    """(H, W, 3) uint8 RGB of a sensor_msgs/msg/Image in rgb8, bgr8 or mono8, rows of any
    ``step`` (padding after each row is dropped). ``Ros2Error`` for another encoding, a size
    out of 8…8192, a ``step`` shorter than a row, or data that is not ``step × height``."""
    if msg.encoding not in CHANNELS:
        raise Ros2Error(
            f"image encoding {msg.encoding!r} is not one of {', '.join(CHANNELS)} "
            "(use image_proc or a camera setting to publish one of them)"
        )
    h, w, c = int(msg.height), int(msg.width), CHANNELS[msg.encoding]
    if not (8 <= h <= MAX_SIDE and 8 <= w <= MAX_SIDE):
        raise Ros2Error(f"image of {w}×{h} pixels is not a plausible size")
    step = int(msg.step)
    if step < w * c:
        raise Ros2Error(f"image step {step} is shorter than a row of {w}×{c} bytes")
    data = np.asarray(msg.data, dtype=np.uint8)
    if data.size != step * h:
        raise Ros2Error(f"image data of {data.size} bytes, its fields say {step}×{h}")
    rows = data.reshape(h, step)[:, : w * c].reshape(h, w, c)
    if msg.encoding == "mono8":
        return np.repeat(rows, 3, axis=2)
    if msg.encoding == "bgr8":
        return np.ascontiguousarray(rows[:, :, ::-1])
    return np.ascontiguousarray(rows)


def image_message(rgb: np.ndarray, frame_id: str, ns: int | None = None) -> Any:
    """A sensor_msgs/msg/Image (rgb8, no padding) of (H, W, 3) uint8 ``rgb``."""
    rgb = np.ascontiguousarray(rgb, dtype=np.uint8)
    if rgb.ndim != 3 or rgb.shape[2] != 3:
        raise ValueError(f"expected (H, W, 3) RGB, got {rgb.shape}")
    h, w, _ = rgb.shape
    return IMAGE.cls()(
        header=header(frame_id, ns),
        height=h,
        width=w,
        encoding="rgb8",
        is_bigendian=0,
        step=w * 3,
        data=rgb.reshape(-1),
    )


def camera_info_message(lens: Lens, frame_id: str, ns: int | None = None) -> Any:
    """A sensor_msgs/msg/CameraInfo of ``lens``: its K, distortion model and coefficients
    (plumb_bob with zeros for a pinhole, as ROS's camera drivers send it), R = I and P = K."""
    K = lens.K
    p = np.hstack([K, np.zeros((3, 1))]).reshape(-1)
    roi = _types("sensor_msgs/msg/RegionOfInterest")(
        x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
    )
    d = lens.coefficients if lens.distorted else np.zeros(5)
    return CAMERA_INFO.cls()(
        header=header(frame_id, ns),
        height=lens.height,
        width=lens.width,
        distortion_model=lens.model if lens.distorted else "plumb_bob",
        d=np.asarray(d, dtype=np.float64),
        k=K.reshape(-1),
        r=np.eye(3).reshape(-1),
        p=p,
        binning_x=0,
        binning_y=0,
        roi=roi,
    )


def lens_of_camera_info(msg: Any, rectified: bool = False) -> Lens:
    """The camera a sensor_msgs/msg/CameraInfo describes: K (or, for a ``rectified`` image
    topic such as image_proc's image_rect, P's left 3×3 and no distortion), the image size,
    and the distortion model with its coefficients ``d``. ``Ros2Error`` for one that is no
    camera: a K that is not [fx, 0, cx, 0, fy, cy, 0, 0, 1], a size out of 8…8192, an
    unknown distortion model or the wrong number of coefficients."""
    k = np.asarray(msg.k, dtype=np.float64)
    p = np.asarray(msg.p, dtype=np.float64)
    if k.shape != (9,) or not np.all(np.isfinite(k)):
        raise Ros2Error("camera_info K is not 9 finite numbers")
    if rectified and (p.shape != (12,) or not np.all(np.isfinite(p))):
        raise Ros2Error("camera_info P is not 12 finite numbers (ros2.rectified needs it)")
    K = p.reshape(3, 4)[:, :3] if rectified else k.reshape(3, 3)
    w, h = int(msg.width), int(msg.height)
    if not (8 <= w <= MAX_SIDE and 8 <= h <= MAX_SIDE):
        raise Ros2Error(f"camera_info of a {w}×{h} image is not a plausible camera")
    d = np.zeros(0) if rectified else np.asarray(msg.d, dtype=np.float64)
    model = str(msg.distortion_model) or "plumb_bob"
    if not np.any(d):  # no distortion: the model's name does not matter
        model, d = "plumb_bob", np.zeros(0)
    try:
        return Lens(K, w, h, model, d)  # type: ignore[arg-type]
    except ValueError as exc:
        raise Ros2Error(f"camera_info: {exc}") from None


class CameraInfoGate:
    """Which camera the images of a ROS 2 camera are taken with. With ``expected`` (the
    scenario's ``[camera]``, ``camera.intrinsics = "config"``) every camera_info must agree
    with it (size exactly, focal lengths to 0.5 %, principal point to 1 px, distortion
    coefficients to 1e-4); without, the first camera_info is the camera, and every later one
    must be the same. ``lens``: the camera, once known; ``accepted``: whether the latest
    camera_info agreed (images go on only then)."""

    def __init__(self, expected: Lens | None) -> None:
        self.expected = expected
        self.lens: Lens | None = expected
        self.accepted = False
        self._first = expected is None

    def offer(self, lens: Lens) -> str | None:
        """Why the camera_info of ``lens`` is refused, or None (accepted)."""
        if self._first:
            self.lens, self._first = lens, False
        why = self._mismatch(lens)
        self.accepted = why is None
        return why

    def _mismatch(self, got: Lens) -> str | None:
        want = self.lens
        assert want is not None
        if self.expected is None:
            if got == want:
                return None
            return (
                f"camera_info changed during the run: {_camera_text(got)}, the run's camera is "
                f"{_camera_text(want)}; images are held (restart to take the new camera)"
            )
        bad = []
        if (got.width, got.height) != (want.width, want.height):
            bad.append(f"size {got.width}×{got.height} (scenario {want.width}×{want.height})")
        for name, (i, j), tol in (
            ("fx", (0, 0), FOCAL_TOLERANCE * want.K[0, 0]),
            ("fy", (1, 1), FOCAL_TOLERANCE * want.K[1, 1]),
            ("cx", (0, 2), CENTRE_TOLERANCE_PX),
            ("cy", (1, 2), CENTRE_TOLERANCE_PX),
        ):
            if abs(got.K[i, j] - want.K[i, j]) > tol:
                bad.append(f"{name} {got.K[i, j]:g} (scenario {want.K[i, j]:g})")
        g, w = got.effective_coefficients, want.effective_coefficients
        same_model = got.model == want.model or not (got.distorted or want.distorted)
        if (
            not same_model
            or len(g) != len(w)
            or np.any(np.abs(np.subtract(g, w)) > DISTORTION_TOLERANCE)
        ):
            bad.append(f"distortion {got.describe()} (scenario {want.describe()})")
        if bad:
            return "camera_info disagrees with [camera]: " + ", ".join(bad)
        return None


def _camera_text(lens: Lens) -> str:
    K = lens.K
    return (
        f"{lens.width}×{lens.height}, fx {K[0, 0]:g} fy {K[1, 1]:g} cx {K[0, 2]:g} "
        f"cy {K[1, 2]:g}, {lens.describe()}"
    )


# ----------------------------------------------------------------------------- twists
def camera_frame(cfg: Ros2Config) -> Frame:
    """The camera optical frame in the robot's base frame (REP-103), from ``[ros2]``'s
    ``camera_xyz_m`` (m) and ``camera_rpy_rad`` (rad, URDF fixed-axis roll, pitch, yaw)."""
    return Frame.from_xyz_rpy(cfg.camera_xyz_m, cfg.camera_rpy_rad)


def vector3(x: float, y: float, z: float) -> Any:
    return _types("geometry_msgs/msg/Vector3")(x=float(x), y=float(y), z=float(z))


def base_twist(model: str, values: np.ndarray, camera: Frame) -> tuple[np.ndarray, np.ndarray]:
    """The base-frame twist (linear, angular; (3,) each, REP-103) of a vservo command.
    planar3: the camera twist (vx, vz, ωy) moved to the base through ``camera`` (the camera
    optical frame's pose in the base frame). unicycle: (v, ω) are the base's own inputs —
    linear.x = v, angular.z = −ω (ω turns right about the camera's downward y). camera6: the
    camera twist (vx, vy, vz, ωx, ωy, ωz) moved the same way — with an identity ``camera``
    frame it stays the camera's, as MoveIt Servo takes it in the camera's frame."""
    values = np.asarray(values, dtype=np.float64)
    if model == "camera6":
        return camera.twist_to_parent(values[:3], values[3:])
    if model == "unicycle":
        return np.array([values[0], 0.0, 0.0]), np.array([0.0, 0.0, -values[1]])
    if model == "planar3":
        vx, vz, wy = values
        return camera.twist_to_parent(np.array([vx, 0.0, vz]), np.array([0.0, wy, 0.0]))
    raise ValueError(f"unknown robot model {model!r}")


def command_values(
    model: str, linear: np.ndarray, angular: np.ndarray, camera: Frame
) -> np.ndarray:
    """The inverse of ``base_twist``: a vservo command of ``model`` from a base twist (what a
    simulated ROS 2 robot does with ``cmd_vel``); the parts the model cannot follow drop (a
    unicycle's linear.y and angular.x, angular.y)."""
    if model == "unicycle":
        return np.array([float(linear[0]), -float(angular[2])])
    v, w = camera.twist_from_parent(linear, angular)
    if model == "camera6":
        return np.concatenate([v, w])
    return np.array([v[0], v[2], w[1]])


def twist_message(linear: np.ndarray, angular: np.ndarray, stamped: bool, frame_id: str) -> Any:
    """geometry_msgs/msg/Twist, or TwistStamped in ``frame_id`` stamped now."""
    twist = TWIST.cls()(linear=vector3(*linear), angular=vector3(*angular))
    if not stamped:
        return twist
    return TWIST_STAMPED.cls()(header=header(frame_id), twist=twist)


def twist_of(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(linear, angular) of a Twist or TwistStamped; ``Ros2Error`` if not finite."""
    twist = getattr(msg, "twist", msg)
    lin = np.array([twist.linear.x, twist.linear.y, twist.linear.z], dtype=np.float64)
    ang = np.array([twist.angular.x, twist.angular.y, twist.angular.z], dtype=np.float64)
    if not (np.all(np.isfinite(lin)) and np.all(np.isfinite(ang))):
        raise Ros2Error("a twist with NaN or Inf")
    return lin, ang


# ----------------------------------------------------------------------------- poses, state
def pose_message(pose: np.ndarray, frame_id: str, ns: int | None = None) -> Any:
    """geometry_msgs/msg/PoseStamped in ``frame_id`` of a ground-plane camera pose (x_m, z_m,
    θ) (3,), in REP-103 axes (``planar_pose_rep103``); or of an arm's camera pose cdMc (6,)
    (t m, θu rad) as it is, ``frame_id`` being the desired camera's optical frame."""
    pose = np.asarray(pose, dtype=np.float64)
    if pose.shape == (6,):
        x, y, z = (float(v) for v in pose[:3])
        qx, qy, qz, qw = thetau_quaternion(pose[3:])
    else:
        x, y, yaw = planar_pose_rep103(pose)
        z, (qx, qy, qz, qw) = 0.0, yaw_quaternion(yaw)
    point = _types("geometry_msgs/msg/Point")(x=x, y=y, z=z)
    quat = _types("geometry_msgs/msg/Quaternion")(x=qx, y=qy, z=qz, w=qw)
    return POSE_STAMPED.cls()(
        header=header(frame_id, ns),
        pose=_types("geometry_msgs/msg/Pose")(position=point, orientation=quat),
    )


def joint_state_message(
    names: tuple[str, ...], position: np.ndarray, velocity: np.ndarray, ns: int | None = None
) -> Any:
    """sensor_msgs/msg/JointState of joint ``names`` at ``position`` (rad) and ``velocity``
    (rad/s), each (len(names),); no efforts."""
    position, velocity = np.asarray(position, np.float64), np.asarray(velocity, np.float64)
    if position.shape != (len(names),) or velocity.shape != (len(names),):
        raise ValueError(f"joint state: {len(names)} names, {position.shape} and {velocity.shape}")
    return JOINT_STATE.cls()(
        header=header("", ns),
        name=list(names),
        position=position,
        velocity=velocity,
        effort=np.zeros(0),
    )


def odometry_message(
    pose: np.ndarray, linear: np.ndarray, angular: np.ndarray, frame_id: str, child_frame_id: str
) -> Any:
    """nav_msgs/msg/Odometry: a ground ``pose`` (x_m, z_m, θ) in ``frame_id`` (REP-103 axes,
    ``pose_message``) and the twist in ``child_frame_id``, covariances unknown (zero)."""
    ps = pose_message(pose, frame_id)
    cov = _types("geometry_msgs/msg/PoseWithCovariance")(pose=ps.pose, covariance=np.zeros(36))
    tw = _types("geometry_msgs/msg/TwistWithCovariance")(
        twist=TWIST.cls()(linear=vector3(*linear), angular=vector3(*angular)),
        covariance=np.zeros(36),
    )
    return ODOMETRY.cls()(header=ps.header, child_frame_id=child_frame_id, pose=cov, twist=tw)


def planar_pose_of(msg: Any) -> np.ndarray:
    """(x_m, z_m, θ) of an Odometry or PoseStamped written by ``pose_message``."""
    pose = msg.pose.pose if hasattr(msg.pose, "pose") else msg.pose
    q = pose.orientation
    yaw = math.atan2(2 * (q.w * q.z + q.x * q.y), 1 - 2 * (q.y**2 + q.z**2))
    return np.array([-pose.position.y, pose.position.x, -yaw])


def servo_state_message(err: ServoError, node: str) -> Any:
    """diagnostic_msgs/msg/DiagnosticStatus of a servo error: level OK while servoing,
    checking or converged, WARN when the target is lost or servoing is paused, ERROR when it
    stopped at a bound (the message says why); its figures as key-value pairs."""
    kv = _types("diagnostic_msgs/msg/KeyValue")
    if err.servo == "stopped":
        level, message = 2, f"stopped: {err.reason}"
    elif err.servo == "paused":
        level, message = 1, "paused" + (f": {err.reason}" if err.reason else "")
    elif err.servo == "checking":
        level, message = 0, err.reason or "pre-flight check"
    elif err.status == "lost":
        level, message = 1, "target lost"
    else:
        level, message = 0, "converged" if err.converged else "servoing"
    values = {
        "frame": str(err.seq),
        "status": err.status,
        "servo": err.servo,
        "converged": str(err.converged).lower(),
        "mean_error_px": f"{err.mean_px:.4f}",
        "error_norm": f"{err.error_norm:.6g}",
        "features": str(err.n_features),
        "gain": f"{err.gain:.4g}",
    }
    return DIAGNOSTIC.cls()(
        level=bytes([level])[0],
        name=f"{node}: visual servo",
        message=message,
        hardware_id=node,
        values=[kv(key=k, value=v) for k, v in values.items()],
    )


def twist_of_odometry(msg: Any) -> tuple[np.ndarray, np.ndarray]:
    """(linear, angular) of a nav_msgs/msg/Odometry's twist (in its child frame);
    ``Ros2Error`` if not finite."""
    return twist_of(msg.twist)


def feature_error_message(err: ServoError) -> Any:
    """std_msgs/msg/Float64MultiArray of e = s − s* (normalised coordinates, (x, y) per
    feature)."""
    dim = _types("std_msgs/msg/MultiArrayDimension")
    n = int(err.error.shape[0])
    layout = _types("std_msgs/msg/MultiArrayLayout")(
        dim=[dim(label="feature_xy", size=n, stride=n)], data_offset=0
    )
    return FLOAT64_ARRAY.cls()(layout=layout, data=np.asarray(err.error, dtype=np.float64))
