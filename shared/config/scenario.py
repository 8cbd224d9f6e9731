"""The scenario: where the robot starts, what the camera sees, how features, control, the
run and the recording are configured. Read from a TOML file (``load_scenario``) or from the
text a recording keeps (``scenario_from_toml``); validated at load."""

from __future__ import annotations

import dataclasses
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from vservo.shared.config.calibration import read_calibration
from vservo.shared.config.ros2 import Ros2Config
from vservo.shared.config.toml import ConfigError, FieldError, build, load_toml, require
from vservo.shared.messages import DISTORTION_COEFFICIENTS, distortion_count_error

ASSET_DIR = Path(__file__).resolve().parent.parent / "assets"

DistortionModel = Literal["plumb_bob", "rational_polynomial", "equidistant"]


def check_distortion(model: str, coefficients: Any) -> str | None:
    """Why ``coefficients`` (a sequence of numbers) cannot be ``model``'s, or None."""
    if model not in DISTORTION_COEFFICIENTS:  # the lens models of ROS's camera_info
        return f"unknown distortion model {model!r} (known: {', '.join(DISTORTION_COEFFICIENTS)})"
    d = [float(c) for c in coefficients]
    if (why := distortion_count_error(model, len(d))) is not None:
        return why
    if not all(math.isfinite(c) for c in d):
        return "distortion coefficients must be finite"
    if any(abs(c) > 1e3 for c in d):
        return "distortion coefficients beyond ±1000 are not a lens"
    return None


@dataclass(frozen=True)
class RobotConfig:
    """``planar3``: the base follows the camera twist (vx, vz, ωy) — the paper's model; on a
    ROS 2 robot that is a holonomic base (mecanum, omnidirectional), which the scenario must
    say with ``holonomic = true``: a differential base ignores the lateral command.
    ``unicycle``: a differential drive, inputs (v, ω), the camera ``camera_offset_m`` ahead
    of the wheel axis (behind it when negative). ``arm``: a 6-DOF eye-in-hand arm taking the
    camera twist (vx, vy, vz, ωx, ωy, ωz) — through MoveIt Servo on a real arm; vservo's
    simulated arm is a Franka Panda with the camera on its flange at ``camera_xyz_m`` and
    ``camera_rpy_rad`` (eMc, as a URDF joint flange → camera optical frame: roll, pitch, yaw
    about fixed x, y, z; ``shared.sim.arm``). Limits apply to the camera twist: every linear
    component to ``max_linear_mps``, every angular one to ``max_angular_rps``; and from one
    command to the next, every linear component changes by at most
    ``max_linear_accel_mps2``, every angular one by at most ``max_angular_accel_rps2``, per
    second (a stop is immediate)."""

    model: Literal["planar3", "unicycle", "arm"] = "planar3"
    holonomic: bool = False
    camera_offset_m: float = 0.0
    camera_xyz_m: tuple[float, float, float] = (0.0, 0.0, 0.05)
    camera_rpy_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    max_linear_mps: float = 0.25
    max_angular_rps: float = 0.6
    max_linear_accel_mps2: float = 1.0
    max_angular_accel_rps2: float = 2.0

    @property
    def command_model(self) -> Literal["planar3", "unicycle", "camera6"]:
        """The command this robot takes: an arm's is the camera twist (``camera6``)."""
        return "camera6" if self.model == "arm" else self.model

    @property
    def limits(self) -> tuple[float, ...]:
        """|component| limits of the command model's camera twist: planar (vx, vz, ωy) —
        also a unicycle's —, an arm's (vx, vy, vz, ωx, ωy, ωz); m/s and rad/s."""
        if self.model == "arm":
            return (self.max_linear_mps,) * 3 + (self.max_angular_rps,) * 3
        return (self.max_linear_mps, self.max_linear_mps, self.max_angular_rps)

    @property
    def command_limits(self) -> tuple[float, ...]:
        """|component| limits of the command (``Command.values``): planar3 (vx, vz, ωy),
        unicycle (v, ω), arm (vx, vy, vz, ωx, ωy, ωz); m/s and rad/s."""
        if self.model == "unicycle":
            return (self.max_linear_mps, self.max_angular_rps)
        return self.limits

    @property
    def accelerations(self) -> tuple[float, ...]:
        """|change| per second of each component of the command (``Command.values``): planar3
        (vx, vz, ωy), unicycle (v, ω), arm (vx, vy, vz, ωx, ωy, ωz); m/s² and rad/s²."""
        lin, ang = self.max_linear_accel_mps2, self.max_angular_accel_rps2
        if self.model == "arm":
            return (lin,) * 3 + (ang,) * 3
        if self.model == "unicycle":
            return (lin, ang)
        return (lin, lin, ang)

    def __post_init__(self) -> None:
        require(self.max_linear_mps > 0, "max_linear_mps", "must be > 0")
        require(self.max_angular_rps > 0, "max_angular_rps", "must be > 0")
        require(self.max_linear_accel_mps2 > 0, "max_linear_accel_mps2", "must be > 0")
        require(self.max_angular_accel_rps2 > 0, "max_angular_accel_rps2", "must be > 0")
        require(abs(self.camera_offset_m) <= 2.0, "camera_offset_m", "must be within ±2 m")
        require(
            all(abs(v) <= 0.5 for v in self.camera_xyz_m),
            "camera_xyz_m",
            "the camera must be within 0.5 m of the flange",
        )
        require(
            all(abs(v) <= 2 * math.pi for v in self.camera_rpy_rad),
            "camera_rpy_rad",
            "angles must be within ±2π",
        )
        require(
            not self.holonomic or self.model == "planar3",
            "holonomic",
            "only a planar3 robot is holonomic",
        )


@dataclass(frozen=True)
class CameraConfig:
    """The camera: pinhole intrinsics in pixels (principal point in the pixel-centre
    convention: the image centre of a 640×480 camera is (319.5, 239.5)) and its lens
    distortion, named as ROS's camera_info and OpenCV name them: ``distortion_model``
    ``plumb_bob`` (k1, k2, p1, p2, k3), ``rational_polynomial`` (k1, k2, p1, p2, k3, k4, k5,
    k6) or ``equidistant`` (fisheye k1…k4), ``distortion`` its coefficients (none: no
    distortion; ``shared.geometry.lens``). ``height_m`` above the floor (simulated planar
    robots).

    ``source``: ``sim`` renders the simulated world (with its lens: the simulator draws the
    distortion); ``ros2`` takes a ROS 2 camera's image and camera_info (``[ros2]``);
    ``opencv`` reads ``device`` through OpenCV's VideoCapture — a camera index (``0``), a
    device (``/dev/video0``), a video file or a stream URL (``rtsp://…``).
    ``intrinsics``: where K and the distortion come from — ``camera_info`` (the first one
    the ROS 2 camera sends; the default with ``source = "ros2"``) or ``config`` (these
    fields; the default otherwise). ``calibration``: a calibration file (the YAML that ROS's
    camera_calibration and camera_info_manager write, or OpenCV's FileStorage YAML), relative
    to the scenario file: its size, K and distortion replace these fields when the scenario
    is loaded. ``renderer``: ``auto`` (``warp`` where it draws the scene, else EGL when
    available, else the TinyRenderer), ``warp`` (the target by its exact homography: a
    planar robot in an empty room), ``egl`` or ``tiny`` (see ``shared.sim.scene``).
    ``encoding``: how the images travel on the bus — ``raw`` pixels (one host: 9 MB/s at
    640×480, 10 Hz) or ``jpeg`` at ``jpeg_quality`` (between hosts; the recorder keeps the
    very bytes, so that a real-time run replays exactly within the recording's size
    budget)."""

    source: Literal["sim", "ros2", "opencv"] = "sim"
    intrinsics: Literal["auto", "camera_info", "config"] = "auto"
    calibration: str = ""
    device: str = ""
    renderer: Literal["auto", "warp", "egl", "tiny"] = "auto"
    width: int = 640
    height: int = 480
    fx: float = 600.0
    fy: float = 600.0
    cx: float = 319.5
    cy: float = 239.5
    distortion_model: DistortionModel = "plumb_bob"
    distortion: tuple[float, ...] = ()
    height_m: float = 0.5
    encoding: Literal["raw", "jpeg"] = "raw"
    jpeg_quality: int = 90

    @property
    def from_camera_info(self) -> bool:
        """Whether K and the distortion come from the ROS 2 camera's camera_info."""
        if self.intrinsics == "auto":
            return self.source == "ros2"
        return self.intrinsics == "camera_info"

    def __post_init__(self) -> None:
        require(32 <= self.width <= 4096, "width", "must be 32…4096 pixels")
        require(32 <= self.height <= 4096, "height", "must be 32…4096 pixels")
        require(self.fx > 0, "fx", "focal lengths must be > 0")
        require(self.fy > 0, "fy", "focal lengths must be > 0")
        require(0 <= self.cx < self.width, "cx", "must lie inside the image (0 ≤ cx < width)")
        require(0 <= self.cy < self.height, "cy", "must lie inside the image (0 ≤ cy < height)")
        require(0 < self.height_m < 5, "height_m", "must be 0…5 m")
        require(1 <= self.jpeg_quality <= 100, "jpeg_quality", "must be 1…100")
        why = check_distortion(self.distortion_model, self.distortion)
        require(why is None, "distortion", str(why))
        require(
            self.intrinsics != "camera_info" or self.source == "ros2",
            "intrinsics",
            "'camera_info' needs a ROS 2 camera (source = 'ros2')",
        )
        opencv = self.source == "opencv"
        require(
            bool(self.device.strip()) == opencv,
            "device",
            "is the OpenCV camera: needed with source = 'opencv', only then",
        )
        require(
            not (self.calibration and self.from_camera_info),
            "calibration",
            "a calibration file gives the intrinsics: set intrinsics = 'config' with it, "
            "or leave it out to take them from camera_info",
        )


@dataclass(frozen=True)
class TargetConfig:
    """A planar textured target facing the desired camera pose, ``distance_m`` ahead of it
    along the optical axis, centred on the optical axis. ``texture``: a file in the package's
    assets, or a path relative to the scenario file."""

    texture: str = "astronaut.png"
    width_m: float = 0.8
    height_m: float = 0.8
    distance_m: float = 1.0

    def __post_init__(self) -> None:
        require(self.width_m > 0, "width_m", "target size must be > 0")
        require(self.height_m > 0, "height_m", "target size must be > 0")
        require(0.1 <= self.distance_m <= 20, "distance_m", "must be 0.1…20 m")


@dataclass(frozen=True)
class PoseConfig:
    """A camera pose relative to the desired one. Planar robots: lateral ``x_m``, forward
    ``z_m`` (toward the target), heading ``theta_rad`` about the camera's y axis (down;
    positive turns right). An arm (``robot.model = "arm"``): ``cMo``, the target's pose in
    the start camera frame as ViSP writes it — (tx, ty, tz) in metres and the θu rotation
    vector in degrees; the target's frame is the desired camera's moved ``distance_m`` along
    its optical axis, so the goal is cMo = (0, 0, distance_m, 0, 0, 0). Empty: start at the
    goal."""

    x_m: float = 0.0
    z_m: float = 0.0
    theta_rad: float = 0.0
    cMo: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        require(abs(self.x_m) <= 5, "x_m", "must be within ±5 m")
        require(abs(self.z_m) <= 5, "z_m", "must be within ±5 m")
        require(abs(self.theta_rad) <= math.pi / 2, "theta_rad", "must be within ±π/2")
        require(len(self.cMo) in (0, 6), "cMo", "must be [tx, ty, tz, θux, θuy, θuz] (m, deg)")
        if self.cMo:
            require(0.1 <= self.cMo[2] <= 20, "cMo", "the target must be 0.1…20 m ahead (tz)")
            angle = math.sqrt(sum(v * v for v in self.cMo[3:]))
            require(angle < 180, "cMo", "the rotation must be below 180°")


@dataclass(frozen=True)
class PerturbationConfig:
    """What the simulation does to the world, never to the reference. Every current image:
    ``illumination`` scales every pixel (0.6 = the paper's 40 % drop; above 1 saturates),
    ``noise_sigma`` Gaussian noise in grey levels, ``blur_sigma_px`` Gaussian blur,
    ``occlusions`` rectangles [u0, v0, u1, v1] as fractions of the image width and height,
    filled with grey. The simulated camera's lens, when it is not the one ``[camera]``
    declares (a wrong or missing calibration): ``distortion_model`` and ``distortion`` (none:
    the camera's own). The simulated robot's faults: ``command_scale`` multiplies each
    component of the command as the robot executes it (planar3 (vx, vz, ωy), unicycle
    (v, ω), arm (vx, vy, vz, ωx, ωy, ωz); −1 turns an axis the wrong way, 0 ignores it; none:
    all 1), and ``camera_yaw_error_rad`` is how far the camera of a planar robot really looks
    to the right of the robot's forward axis (a camera mounted askew)."""

    illumination: float = 1.0
    noise_sigma: float = 0.0
    blur_sigma_px: float = 0.0
    occlusions: tuple[tuple[float, float, float, float], ...] = ()
    distortion_model: DistortionModel = "plumb_bob"
    distortion: tuple[float, ...] = ()
    command_scale: tuple[float, ...] = ()
    camera_yaw_error_rad: float = 0.0

    def __post_init__(self) -> None:
        require(0.05 <= self.illumination <= 3.0, "illumination", "must be 0.05…3")
        require(0 <= self.noise_sigma <= 100, "noise_sigma", "must be 0…100 grey levels")
        require(0 <= self.blur_sigma_px <= 20, "blur_sigma_px", "must be 0…20 px")
        for i, (u0, v0, u1, v1) in enumerate(self.occlusions):
            ok = 0 <= u0 < u1 <= 1 and 0 <= v0 < v1 <= 1
            require(ok, f"occlusions[{i}]", "must be [u0, v0, u1, v1] with 0 ≤ u0 < u1 ≤ 1")
        why = check_distortion(self.distortion_model, self.distortion)
        require(why is None, "distortion", str(why))
        require(all(abs(v) <= 10 for v in self.command_scale), "command_scale", "within ±10")
        require(abs(self.camera_yaw_error_rad) <= math.pi, "camera_yaw_error_rad", "within ±π")


@dataclass(frozen=True)
class WorldConfig:
    """What surrounds the target: ``room`` ``empty`` (the target alone in a grey world) or
    ``cluttered`` (``shared.sim.room``: floor, walls, furniture when ``furniture``, and
    ``posters`` distractor posters on the back wall)."""

    room: Literal["empty", "cluttered"] = "empty"
    posters: int = 4
    furniture: bool = True

    def __post_init__(self) -> None:
        require(0 <= self.posters <= 12, "posters", "must be 0…12")


@dataclass(frozen=True)
class FeaturesConfig:
    """Detector, Lowe ratio, robust estimator and its reprojection threshold (pixels).
    ``max_features``: the strongest N points of each image (500: the campaigns converge as
    with 1000, on the same trials, at a lower latency; docs/benchmarks.md).
    ``surf_initial_step``: SURF's sampling step in its first octave (1 or 2).
    ``threads``: the threads SURF's kernels and the matcher run on (the same features and
    matches whatever the count; 2, the measured winner for image→command latency on a 2-core
    machine).
    ``reference_image``: optional image file for the desired view (relative to the scenario
    file); empty means the camera renders it at the desired pose."""

    detector: Literal["surf", "sift", "orb"] = "surf"
    estimator: Literal["prosac", "ransac", "opencv-prosac", "opencv-ransac", "opencv-magsac"] = (
        "prosac"
    )
    ratio: float = 0.8
    threshold_px: float = 3.0
    confidence: float = 0.999
    max_iterations: int = 10000
    max_features: int = 500
    # SURF's sampling step in its first octave: 1 (OpenCV's) samples every pixel, which is
    # what matches OpenCV's SURF on real JPEG and blurred photographs; 2 is the paper's, faster
    # and less repeatable (docs/benchmarks.md, "Features").
    surf_initial_step: int = 1
    threads: int = 2
    reference_image: str = ""

    def __post_init__(self) -> None:
        require(0 < self.ratio <= 1, "ratio", "must be in (0, 1]")
        require(0 < self.threshold_px <= 50, "threshold_px", "must be in (0, 50] px")
        require(0.5 <= self.confidence < 1, "confidence", "must be in [0.5, 1)")
        require(1 <= self.max_iterations <= 1_000_000, "max_iterations", "must be 1…1e6")
        require(10 <= self.max_features <= 100_000, "max_features", "must be 10…100000")
        require(self.surf_initial_step in (1, 2), "surf_initial_step", "must be 1 or 2")
        require(1 <= self.threads <= 64, "threads", "must be 1…64")


@dataclass(frozen=True)
class ControlConfig:
    """The law V = −λ·L̂⁺·e (paper eq. 6).

    ``interaction``: where L̂ is evaluated (current, desired or mean). ``depth``: Z from the
    desired pose (``desired``) or per point from the homography (``homography``).
    ``gain_mode`` ``adaptive``: λ(‖e‖) = (λ0 − λ∞)·exp(−λ'0·‖e‖/(λ0 − λ∞)) + λ∞ with
    λ0 = ``gain_zero``, λ∞ = ``gain``, λ'0 = ``gain_slope``. ``max_condition``: above this
    condition number of L̂ the pseudo-inverse is damped. Converged when, for
    ``convergence_frames`` frames in a row, the mean feature error is below ``convergence_px``
    and every component of the command is below ``convergence_twist`` of its limit (so that a
    robot held off its goal by a compensating command is not converged).
    ``features``: ``inliers`` stacks the inlier matches (the paper's); ``transferred`` uses a
    fixed ``grid``×``grid`` set of points on the target in the desired image, mapped into the
    current image by the estimated homography (the same features every frame).
    ``weighting``: ``huber`` or ``tukey`` weights each inlier feature by its transfer residual
    under the homography (robust scale: 1.4826 × median residual), ``none`` the paper's;
    it applies to ``inliers`` only (transferred points have no residual).
    ``law``: ``ibvs`` is V = −λ·L̂⁺·e (through the robot Jacobian for a unicycle); ``unicycle``
    steers a differential-drive robot from the camera pose the homography gives, ``gain``
    its rate (1/s; ``shared.control.unicycle``); ``auto`` is ``unicycle`` for a unicycle
    robot and ``ibvs`` otherwise (``Scenario.law``). ``sequencing_mu`` > 0: task sequencing,
    V = −λ·L̂⁺·e + λ·(L̂⁺·e)(0)·exp(−μt), so that the first command is zero instead of a jump
    (``shared.control.law.compute_command``)."""

    law: Literal["auto", "ibvs", "unicycle"] = "auto"
    gain: float = 1.0
    # Defaults chosen by the campaign (docs/benchmarks.md, "Robustness campaign"): adaptive
    # gain and transferred features took fewer iterations than the paper's constant gain and
    # stacked inliers on the same trials, and lost none.
    gain_mode: Literal["constant", "adaptive"] = "adaptive"
    gain_zero: float = 2.0
    gain_slope: float = 30.0
    interaction: Literal["current", "desired", "mean"] = "desired"
    depth: Literal["desired", "homography"] = "desired"
    max_condition: float = 1e4
    min_features: int = 6
    convergence_px: float = 0.5
    convergence_frames: int = 3
    convergence_twist: float = 0.02
    features: Literal["inliers", "transferred"] = "transferred"
    grid: int = 5
    weighting: Literal["none", "huber", "tukey"] = "none"
    sequencing_mu: float = 0.0

    def __post_init__(self) -> None:
        require(0 < self.gain <= 20, "gain", "must be in (0, 20]")
        require(0 <= self.sequencing_mu <= 100, "sequencing_mu", "must be 0 (off) … 100 (1/s)")
        require(2 <= self.grid <= 20, "grid", "must be 2…20 points a side")
        require(self.gain_zero >= self.gain, "gain_zero", "λ0 must be ≥ gain (λ∞)")
        require(self.gain_slope > 0, "gain_slope", "must be > 0")
        require(self.max_condition > 1, "max_condition", "must be > 1")
        require(self.min_features >= 2, "min_features", "must be ≥ 2 (3 DOF need 2 points)")
        require(self.convergence_px > 0, "convergence_px", "must be > 0")
        require(self.convergence_frames >= 1, "convergence_frames", "must be ≥ 1")
        require(
            0 < self.convergence_twist <= 1,
            "convergence_twist",
            "must be in (0, 1]: a fraction of the robot's limits",
        )


@dataclass(frozen=True)
class RunConfig:
    """``lockstep``: the simulator advances one tick of ``dt_s`` when the command for the
    current frame arrives, re-sending the state every ``resend_s`` meanwhile (deterministic).
    ``realtime``: ticks at ``rate_hz`` with the latest command, zero velocity when it is older
    than ``stale_command_s``. ``vservo run`` gives up after ``timeout_s`` in all, or when no
    new frame has come through the loop for ``stall_timeout_s``.

    The bounds of servoing (``shared.control.safety``), as nav2's progress checker: servoing
    stops — a zero twist, then nothing, the reason in the servo state — when the mean feature
    error has not fallen by ``progress_fraction`` of itself within ``progress_window_s``
    seconds (errors under twice the convergence threshold count as progress), when the
    camera has travelled more than ``max_travel_factor`` × the distance of its start from
    the goal (as the first frame's homography puts it, its turn counted as the arc it
    sweeps at the target's distance; at least 10 cm), or when the error grows past
    ``max_error_growth`` × its first value (at least a tenth of the image's width). The
    defaults hold with margin for every law here: on 40 random starts the unicycle law,
    which backs off before it approaches, travelled up to 5.7 × its start's distance, grew
    its error up to 4.1 × and went 3.3 s without progress.

    ``start``: servoing at the start — ``running``, ``paused`` (a zero twist, then nothing,
    until resumed: ``vservo servo resume``, the ROS 2 topic ``~/enable``), ``check`` (the
    pre-flight check at once, then paused: what ``vservo check`` runs), or ``auto``: paused
    on a real robot (a camera that is not ``sim``), running in simulation (``vservo run``
    always starts running). ``preflight``: before servoing starts, the pre-flight check
    probes every axis, and servoing starts only if each one moves the image as the model
    predicts (``shared.control.preflight``)."""

    mode: Literal["lockstep", "realtime"] = "lockstep"
    max_iterations: int = 300
    dt_s: float = 0.1
    rate_hz: float = 10.0
    stale_command_s: float = 0.5
    resend_s: float = 2.0
    timeout_s: float = 600.0
    stall_timeout_s: float = 30.0
    progress_fraction: float = 0.1
    progress_window_s: float = 15.0
    max_travel_factor: float = 10.0
    max_error_growth: float = 6.0
    start: Literal["auto", "running", "paused", "check"] = "auto"
    preflight: bool = False

    @property
    def period_s(self) -> float:
        """Seconds per tick in this run's mode: ``dt_s`` in lockstep, 1 / ``rate_hz`` in real
        time."""
        return self.dt_s if self.mode == "lockstep" else 1.0 / self.rate_hz

    def __post_init__(self) -> None:
        require(self.stall_timeout_s > self.resend_s, "stall_timeout_s", "must exceed resend_s")
        require(1 <= self.max_iterations <= 1_000_000, "max_iterations", "must be 1…1e6")
        require(0 < self.dt_s <= 1, "dt_s", "must be in (0, 1] s")
        require(0 < self.rate_hz <= 200, "rate_hz", "must be in (0, 200] Hz")
        require(0 < self.stale_command_s <= 10, "stale_command_s", "must be in (0, 10] s")
        require(0.05 <= self.resend_s <= 60, "resend_s", "must be 0.05…60 s")
        require(self.timeout_s > 0, "timeout_s", "must be > 0 s")
        require(0 < self.progress_fraction < 1, "progress_fraction", "must be in (0, 1)")
        require(1 <= self.progress_window_s <= 3600, "progress_window_s", "must be 1…3600 s")
        require(1 < self.max_travel_factor <= 100, "max_travel_factor", "must be in (1, 100]")
        require(1 < self.max_error_growth <= 100, "max_error_growth", "must be in (1, 100]")


@dataclass(frozen=True)
class RecordingConfig:
    """How the recorder stores camera images: ``raw`` (lossless, largest), ``png`` (lossless,
    compressed) or ``jpeg`` at ``jpeg_quality`` (lossy: replay ``--check`` tolerances do not
    hold on JPEG frames); ``auto`` (the default) is ``raw`` in lockstep, so that a lockstep
    run replays exactly, and ``jpeg`` in real time, where a run is open-ended (raw 640×480
    frames at 10 Hz are 9 MB/s). ``min_free_mb``: below this much free space on the
    recording's disk the recorder stores no more images (scalars, matches and commands go
    on), says so in its log and in ``vservo status``, and resumes above twice as much."""

    images: Literal["auto", "raw", "png", "jpeg"] = "auto"
    jpeg_quality: int = 75
    min_free_mb: float = 500.0

    def __post_init__(self) -> None:
        require(1 <= self.jpeg_quality <= 100, "jpeg_quality", "must be 1…100")
        require(0 <= self.min_free_mb <= 1e9, "min_free_mb", "must be 0…1e9")

    def image_format(self, mode: str) -> Literal["raw", "png", "jpeg"]:
        """The format for a run in ``mode`` (``lockstep`` or ``realtime``)."""
        if self.images == "auto":
            return "raw" if mode == "lockstep" else "jpeg"
        return self.images


@dataclass(frozen=True)
class Scenario:
    """A whole servoing scenario. ``path`` is the file it came from (set by the loader)."""

    name: str
    description: str = ""
    seed: int = 0
    robot: RobotConfig = field(default_factory=RobotConfig)
    camera: CameraConfig = field(default_factory=CameraConfig)
    target: TargetConfig = field(default_factory=TargetConfig)
    start: PoseConfig = field(default_factory=PoseConfig)
    perturbations: PerturbationConfig = field(default_factory=PerturbationConfig)
    world: WorldConfig = field(default_factory=WorldConfig)
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    run: RunConfig = field(default_factory=RunConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    ros2: Ros2Config = field(default_factory=Ros2Config)
    path: str = ""

    def __post_init__(self) -> None:
        require(bool(self.name.strip()), "name", "must not be empty")
        require(0 <= self.seed < 2**63, "seed", "must be a non-negative 64-bit integer")
        cam, robot, ros2 = self.camera, self.robot, self.ros2
        if cam.source == "ros2":
            require(ros2.enabled, "ros2.enabled", "must be true for a ROS 2 camera")
        if cam.source != "sim":
            why = f"a real camera (camera.source = {cam.source!r})"
            require(self.run.mode == "realtime", "run.mode", f"must be 'realtime' for {why}")
            require(
                bool(self.features.reference_image),
                "features.reference_image",
                f"must name the goal image for {why}: taken at the goal with 'vservo capture'",
            )
        if ros2.simulate_robot:
            require(
                cam.source == "ros2",
                "ros2.simulate_robot",
                "the simulated ROS 2 robot needs camera.source = 'ros2'",
            )
        if ros2.enabled and robot.model == "planar3":
            require(
                robot.holonomic,
                "ros2.enabled",
                "sends cmd_vel to a real base, and robot.model = 'planar3' commands the "
                "lateral velocity (cmd_vel's linear.y), which a differential base ignores: "
                "set robot.model = 'unicycle' for a differential base, or robot.holonomic = "
                "true for a holonomic one (mecanum, omnidirectional)",
            )
        if ros2.enabled and robot.model == "unicycle":
            x, y, _ = ros2.camera_xyz_m
            require(
                abs(x - robot.camera_offset_m) <= 1e-3,
                "ros2.camera_xyz_m",
                f"puts the camera {x:g} m ahead of base_link, robot.camera_offset_m "
                f"{robot.camera_offset_m:g} m ahead of the wheel axis: on a "
                "differential base they are one distance (base_link on the axis), "
                "make them equal",
            )
            require(
                abs(y) <= 0.01,
                "ros2.camera_xyz_m",
                "the unicycle law needs the camera on the robot's forward axis (y = 0)",
            )
        if ros2.simulated_base != "auto":
            planar = robot.model != "arm" and not self.perturbations.command_scale
            require(planar, "ros2.simulated_base", "is a planar robot's, without command_scale")
        n_command = len(robot.command_limits)
        require(
            len(self.perturbations.command_scale) in (0, n_command),
            "perturbations.command_scale",
            f"a {robot.model} robot's command has {n_command} components",
        )
        if self.control.law == "unicycle":
            require(
                robot.model == "unicycle",
                "control.law",
                "'unicycle' steers a unicycle robot (robot.model = 'unicycle')",
            )
        require(
            self.camera.renderer != "warp" or self.target_alone,
            "camera.renderer",
            "'warp' draws the target alone, for a planar robot in an empty room "
            "(world.room = 'empty'); 'auto' chooses pybullet's renderer elsewhere",
        )
        if robot.model == "arm":
            require(
                (self.start.x_m, self.start.z_m, self.start.theta_rad) == (0, 0, 0),
                "start",
                "an arm's start is start.cMo, not x_m, z_m, theta_rad",
            )
            require(
                self.world.room == "empty",
                "world.room",
                "the cluttered room is laid out for the planar robots' floor",
            )
        else:
            require(self.start.cMo == (), "start.cMo", "is an arm's start (robot.model = 'arm')")

    @property
    def target_alone(self) -> bool:
        """Whether the target is all the simulated camera can see: a planar robot (an arm's
        flange camera may see the arm) in an empty room. The ``warp`` renderer draws such a
        world (``shared.sim.warp``)."""
        return self.robot.model != "arm" and self.world.room == "empty"

    @property
    def starts_paused(self) -> bool:
        """Whether servoing starts paused (``run.start``; ``auto``: on a real robot)."""
        if self.run.start == "auto":
            return self.camera.source != "sim"
        return self.run.start == "paused"

    def with_calibration(self) -> Scenario:
        """The scenario with ``camera.calibration``'s size, K and distortion in ``[camera]``
        (and the file's name cleared: the numbers are the scenario's now); itself without
        one. ``ConfigError`` naming the file and what is wrong with it."""
        if not self.camera.calibration:
            return self
        path = self.resolve(self.camera.calibration)
        where = self.path or self.name
        try:
            values = read_calibration(path)
        except ConfigError as exc:
            raise ConfigError(f"{where}: camera.calibration: {path}: {exc}") from None
        merged = {**dataclasses.asdict(self.camera), **values, "calibration": ""}
        try:
            camera = build(CameraConfig, merged, "camera")
        except FieldError as exc:
            raise ConfigError(
                f"{where}: camera.calibration: {path}: {exc.reason} ({exc.path})"
            ) from None
        return dataclasses.replace(self, camera=camera)

    @property
    def law(self) -> Literal["ibvs", "unicycle"]:
        """The control law in use: ``control.law``, with ``auto`` resolved by the robot."""
        if self.control.law != "auto":
            return self.control.law
        return "unicycle" if self.robot.model == "unicycle" else "ibvs"

    def resolve(self, relative: str) -> Path:
        """A file named in the scenario: relative to the scenario file, else a packaged asset."""
        p = Path(relative)
        if p.is_absolute():
            return p
        if self.path and (Path(self.path).parent / p).exists():
            return Path(self.path).parent / p
        return ASSET_DIR / p

    def texture_path(self) -> Path:
        return self.resolve(self.target.texture)

    @property
    def camera_device(self) -> str:
        """``camera.device`` as OpenCV opens it: an index, a device, a URL as they are; a
        video file relative to the scenario file."""
        device = self.camera.device
        if not self.path or device.isdigit() or "://" in device or Path(device).is_absolute():
            return device
        beside = Path(self.path).parent / device
        return str(beside) if beside.exists() else device

    def check_files(self) -> None:
        """Raise ``ConfigError`` if a file the scenario names does not exist — but the goal
        image, which may be the one ``vservo capture`` is about to take (``check_reference``
        where it is read)."""
        named = {
            "target.texture": self.target.texture,
            "camera.calibration": self.camera.calibration,
        }
        self._check_named(named)

    def check_reference(self) -> None:
        """Raise ``ConfigError`` if ``features.reference_image`` names no file (the features
        service reads it, and a stack that runs features checks it before it starts)."""
        self._check_named({"features.reference_image": self.features.reference_image})

    def _check_named(self, named: dict[str, str]) -> None:
        where = self.path or self.name
        for field_name, value in named.items():
            if value and not self.resolve(value).exists():
                raise ConfigError(f"{where}: {field_name}: no file {self.resolve(value)}")

    def with_overrides(self, **sections: dict[str, Any]) -> Scenario:
        """A copy with fields replaced, e.g. ``with_overrides(run={"max_iterations": 5})``;
        validated like a file."""
        values: dict[str, Any] = {}
        hints = typing.get_type_hints(Scenario)
        for name, changes in sections.items():
            where = self.path or self.name
            if name not in hints or not dataclasses.is_dataclass(hints[name]):
                raise ConfigError(f"{where}: {name}: unknown section")
            merged = {**dataclasses.asdict(getattr(self, name)), **changes}
            try:
                values[name] = build(hints[name], merged, name)
            except FieldError as exc:
                raise ConfigError(f"{where}: {exc.path}: {exc.reason}") from None
        try:
            changed = dataclasses.replace(self, **values)
        except FieldError as exc:  # a rule between sections
            raise ConfigError(f"{self.path or self.name}: {exc.path}: {exc.reason}") from None
        changed.check_files()
        return changed.with_calibration()


def scenario_from_toml(text: str, where: str = "(recorded scenario)") -> Scenario:
    """Parse and validate scenario TOML text; raise ``ConfigError`` naming ``where``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from None
    try:
        return build(Scenario, data, "")
    except FieldError as exc:
        raise ConfigError(f"{where}: {exc.path}: {exc.reason}") from None


# Tables a scenario file may hold for another reader: ``[campaign]``, the Monte Carlo study
# around the scenario, is ``vservo bench campaign --scenario``'s (validated there); a run
# leaves it out.
OTHER_SECTIONS = ("campaign",)


def load_scenario(path: str | Path) -> Scenario:
    """Load and validate the scenario file ``path``, and check the files it names (the goal
    image only where it is read: ``check_reference``); raise ``ConfigError``. (Scenarios by
    name: ``deploy.catalogue``.)"""
    scenario = load_toml(Scenario, Path(path), OTHER_SECTIONS)
    scenario.check_files()
    return scenario.with_calibration()
