"""Versioned msgpack schemas for everything that crosses the bus.

A message is a msgpack map ``{"schema": NAME, "v": MAJOR, "seq": k, "stamp": t, ...}``. ``seq``
is the simulator tick (frame index) the message belongs to, ``stamp`` the simulated time of
that tick in seconds. Arrays travel as ``{"dtype", "shape", "data"}``: the numpy dtype name
(``float64``, ``uint8``, ``bool`` …), the shape, and raw little-endian C-order bytes.
Decoding validates types, dtypes, shapes and finiteness and raises ``MessageError`` — the only
exception a decoder raises — so a service can drop and count a bad payload.
"""

from __future__ import annotations

import dataclasses
import math
import types
import typing
from dataclasses import dataclass, field
from typing import Any, ClassVar, Self

import msgpack
import numpy as np

from vservo.shared.codec import decode_image, encode_jpeg

VERSION = 1
MAX_PAYLOAD_BYTES = 64 * 1024 * 1024
MAX_MATCHES = 100_000
# The lens models of ROS's sensor_msgs/CameraInfo (``distortion_model``) and how many
# coefficients each takes (``shared.geometry.lens``): plumb_bob 5 (4 is OpenCV's k3 = 0), the
# others exactly their count. None, or all zero: no distortion.
DISTORTION_COEFFICIENTS: dict[str, tuple[int, ...]] = {
    "plumb_bob": (4, 5),
    "rational_polynomial": (8,),
    "equidistant": (4,),
}


def distortion_count_error(model: str, n: int) -> str | None:
    """Why ``n`` coefficients cannot be the lens model ``model``'s (none is a pinhole), or
    None; ``model`` one of ``DISTORTION_COEFFICIENTS``."""
    counts = DISTORTION_COEFFICIENTS[model]
    if n and n not in counts:
        return f"{model} takes {' or '.join(map(str, counts))} coefficients, got {n}"
    return None


class MessageError(ValueError):
    """A payload that is not a valid message of the expected schema."""


def _array_spec(dtype: str, shape: tuple[int | None, ...], *, optional: bool = False) -> Any:
    if optional:  # None unless given
        return field(default=None, metadata={"array": (np.dtype(dtype), shape, optional)})
    return field(metadata={"array": (np.dtype(dtype), shape, optional)})


def _choice(*values: str) -> Any:
    return field(default=values[0], metadata={"choices": values})


def _encode_array(a: np.ndarray, dtype: np.dtype) -> dict[str, Any]:
    a = np.ascontiguousarray(a, dtype=dtype.newbyteorder("<"))
    return {"dtype": dtype.name, "shape": list(a.shape), "data": a.tobytes()}


def _decode_array(
    where: str, raw: Any, dtype: np.dtype, shape: tuple[int | None, ...]
) -> np.ndarray:
    if not isinstance(raw, dict) or set(raw) != {"dtype", "shape", "data"}:
        raise MessageError(f"{where}: expected an array map with dtype, shape and data")
    if raw["dtype"] != dtype.name:
        raise MessageError(f"{where}: dtype {raw['dtype']!r}, expected {dtype.name}")
    got = raw["shape"]
    if not isinstance(got, list) or len(got) != len(shape):
        raise MessageError(f"{where}: shape {got!r}, expected {len(shape)} dimensions")
    for dim, want in zip(got, shape, strict=True):
        if not isinstance(dim, int) or isinstance(dim, bool) or dim < 0:
            raise MessageError(f"{where}: shape {got!r} is not a list of sizes")
        if want is not None and dim != want:
            raise MessageError(f"{where}: shape {got!r}, expected {list(shape)}")
    data = raw["data"]
    count = math.prod(got)
    if not isinstance(data, bytes) or len(data) != count * dtype.itemsize:
        raise MessageError(
            f"{where}: {len(data) if isinstance(data, bytes) else 'no'} data bytes "
            f"for shape {got} of {dtype.name}"
        )
    if dtype.kind == "b" and data.translate(None, b"\x00\x01"):
        # numpy would take any byte as a bool, keeping the byte: 2 is True yet sums as 2.
        raise MessageError(f"{where}: a bool array holds bytes other than 0 and 1")
    a = np.frombuffer(data, dtype=dtype.newbyteorder("<")).reshape(got).astype(dtype, copy=False)
    if a.dtype.kind == "f" and not np.all(np.isfinite(a)):
        raise MessageError(f"{where}: contains NaN or Inf")
    return a


def _decode_scalar(where: str, kind: Any, raw: Any) -> Any:
    if kind is bool:
        if not isinstance(raw, bool):
            raise MessageError(f"{where}: expected a boolean, got {type(raw).__name__}")
        return raw
    if kind is int:
        if not isinstance(raw, int) or isinstance(raw, bool):
            raise MessageError(f"{where}: expected an integer, got {type(raw).__name__}")
        return raw
    if kind is float:
        if not isinstance(raw, int | float) or isinstance(raw, bool):
            raise MessageError(f"{where}: expected a number, got {type(raw).__name__}")
        if not math.isfinite(raw):
            raise MessageError(f"{where}: {raw} is not finite")
        return float(raw)
    if kind is str:
        if not isinstance(raw, str) or len(raw) > 4096:
            raise MessageError(f"{where}: expected a string")
        return raw
    raise TypeError(f"unsupported field kind {kind!r}")  # programming error, not bad input


def _decode_mapping(where: str, raw: Any, value_kind: Any) -> dict[str, Any]:
    if not isinstance(raw, dict) or len(raw) > 256:
        raise MessageError(f"{where}: expected a map of at most 256 entries")
    out = {}
    for k, v in raw.items():
        if not isinstance(k, str):
            raise MessageError(f"{where}: keys must be strings")
        out[k] = _decode_scalar(f"{where}.{k}", value_kind, v)
    return out


def _kind(tp: Any) -> Any:
    """How a field of type ``tp`` (a resolved annotation) is decoded: a scalar type,
    ``("map", value type)`` or ``"array"``. Raises ``TypeError`` for any other type, when the
    class is first decoded: a message with a field nobody can decode never ships silently."""
    if tp in (int, float, str, bool):
        return tp
    origin, args = typing.get_origin(tp), typing.get_args(tp)
    if origin is dict and len(args) == 2 and args[0] is str and args[1] in (int, float, str):
        return ("map", args[1])
    if tp is np.ndarray or (
        origin in (typing.Union, types.UnionType) and set(args) == {np.ndarray, type(None)}
    ):
        return "array"
    raise TypeError(f"no decoder for a message field of type {tp!r}")


_FIELD_KINDS: dict[type, dict[str, Any]] = {}


def _field_kinds(cls: type) -> dict[str, Any]:
    """{field name: kind} of a message class, from its resolved type hints (once)."""
    if cls not in _FIELD_KINDS:
        hints = typing.get_type_hints(cls)
        _FIELD_KINDS[cls] = {f.name: _kind(hints[f.name]) for f in dataclasses.fields(cls)}
    return _FIELD_KINDS[cls]


@dataclass(kw_only=True)
class Message:
    """Base of all messages: ``seq`` (tick index, ≥ 0) and ``stamp`` (simulated time, s)."""

    SCHEMA: ClassVar[str] = ""
    seq: int
    stamp: float

    def _not_sent(self) -> frozenset[str]:
        """Fields that travel as None although they are set (derived from another field)."""
        return frozenset()

    def encode(self) -> bytes:
        body: dict[str, Any] = {"schema": self.SCHEMA, "v": VERSION}
        skipped = self._not_sent()
        for f in dataclasses.fields(self):
            value = None if f.name in skipped else getattr(self, f.name)
            if "array" in f.metadata and value is not None:
                value = _encode_array(np.asarray(value), f.metadata["array"][0])
            body[f.name] = value
        return msgpack.packb(body, use_bin_type=True)

    @classmethod
    def decode(cls, payload: bytes) -> Self:
        where = cls.SCHEMA
        if not isinstance(payload, bytes | bytearray | memoryview):
            raise MessageError(f"{where}: payload is not bytes")
        if len(payload) > MAX_PAYLOAD_BYTES:
            raise MessageError(f"{where}: payload of {len(payload)} bytes is too large")
        try:
            obj = msgpack.unpackb(payload, raw=False, strict_map_key=True)
        except Exception as exc:  # msgpack raises several unrelated types
            raise MessageError(
                f"{where}: not valid msgpack ({type(exc).__name__}: {exc})"
            ) from None
        if not isinstance(obj, dict):
            raise MessageError(f"{where}: expected a map, got {type(obj).__name__}")
        if obj.get("schema") != cls.SCHEMA:
            raise MessageError(f"{where}: schema is {obj.get('schema')!r}")
        version = obj.get("v")
        if version != VERSION:
            raise MessageError(
                f"{where}: unsupported version {version!r} (this build reads {VERSION})"
            )
        values: dict[str, Any] = {}
        for f in dataclasses.fields(cls):
            fw = f"{where}.{f.name}"
            if f.name not in obj:
                raise MessageError(f"{fw}: missing")
            raw = obj[f.name]
            kind = _field_kinds(cls)[f.name]
            if kind == "array":
                dtype, shape, optional = f.metadata["array"]
                if raw is None and optional:
                    values[f.name] = None
                    continue
                values[f.name] = _decode_array(fw, raw, dtype, shape)
            elif isinstance(kind, tuple):
                values[f.name] = _decode_mapping(fw, raw, kind[1])
            else:
                values[f.name] = _decode_scalar(fw, kind, raw)
                choices = f.metadata.get("choices")
                if choices and values[f.name] not in choices:
                    raise MessageError(f"{fw}: {raw!r} is not one of {', '.join(choices)}")
        msg = cls(**values)
        msg.validate()
        return msg

    def validate(self) -> None:
        """Cross-field checks after decoding; raise ``MessageError``."""
        if self.seq < 0:
            raise MessageError(f"{self.SCHEMA}.seq: {self.seq} is negative")


@dataclass(kw_only=True)
class State(Message):
    """Simulator state at tick ``seq``.

    Planar robots: ``pose`` (3,) float64, the true camera pose in the ground frame of the
    desired pose — (x_m, z_m, theta_rad): lateral, forward, heading about the camera's y axis
    (down); ``twist`` (3,), the camera twist (vx m/s, vz m/s, ωy rad/s) applied during the
    previous tick, after saturation. An arm: ``pose`` (6,), the current camera in the desired
    camera's frame, cdMc as (tx, ty, tz) m and θu rad; ``twist`` (6,) (vx, vy, vz m/s,
    ωx, ωy, ωz rad/s) in the camera frame; ``joints`` and ``joint_velocities`` (7,) in rad and
    rad/s; ``links`` (K, 3), optional, the arm drawn as a polyline in the desired camera's
    frame (m): its base, each joint's origin, the flange and the camera. The desired pose is
    zero, so ``pose`` is also the pose error. ``mode``: ``lockstep`` or ``realtime``.
    """

    SCHEMA: ClassVar[str] = "vservo.state"
    pose: np.ndarray = _array_spec("float64", (None,))
    twist: np.ndarray = _array_spec("float64", (None,))
    mode: str = _choice("lockstep", "realtime")
    joints: np.ndarray | None = _array_spec("float64", (None,), optional=True)
    joint_velocities: np.ndarray | None = _array_spec("float64", (None,), optional=True)
    links: np.ndarray | None = _array_spec("float64", (None, 3), optional=True)

    def validate(self) -> None:
        super().validate()
        n = self.pose.shape[0]
        if n not in (3, 6) or self.twist.shape != (n,):
            raise MessageError(
                f"{self.SCHEMA}: pose and twist must both be (3,) or (6,), got "
                f"{self.pose.shape} and {self.twist.shape}"
            )
        arm = (self.joints is not None, self.joint_velocities is not None)
        if arm != (n == 6, n == 6):
            raise MessageError(f"{self.SCHEMA}: joints and joint velocities go with a (6,) pose")
        if self.joints is not None and self.joint_velocities is not None:
            if self.joints.shape != (7,) or self.joint_velocities.shape != (7,):
                raise MessageError(f"{self.SCHEMA}: an arm's joints must be (7,)")
        if self.links is not None:
            if self.joints is None or len(self.links) < 2:
                raise MessageError(f"{self.SCHEMA}: links are an arm's, at least 2 points")


def _check_camera_matrix(where: str, K: np.ndarray) -> None:
    if K[0, 0] <= 0 or K[1, 1] <= 0 or K[0, 1] != 0 or K[1, 0] != 0 or list(K[2]) != [0, 0, 1]:
        raise MessageError(f"{where}: not a camera matrix [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]")


@dataclass(kw_only=True)
class Image(Message):
    """A camera image for the state of tick ``seq``, with the camera that took it.

    ``pixels``: (H, W, 3) uint8 RGB, rows top to bottom, as the camera gives them (raw: with
    its lens's distortion). ``camera_matrix`` (3, 3) K in pixels, ``distortion`` (n,) the
    coefficients of the lens model ``distortion_model`` (as ROS's camera_info names them;
    none: a pinhole). ``pose``: (3,) or (6,) float64, the true pose it was rendered at (see
    ``State``), or None from a real camera, which does not know it. ``render_ms``: time to
    render and perturb it.

    ``jpeg``: (n,) uint8, the JPEG file the image travels as (``camera.encoding = "jpeg"``),
    or None for raw pixels. With it, the wire carries the JPEG and no pixels, and ``pixels``
    are the JPEG decoded (``shared.codec.decode_image``): every receiver, and the sender,
    sees the same pixels, and a recording that keeps the bytes keeps them too.
    """

    SCHEMA: ClassVar[str] = "vservo.image"
    pose: np.ndarray | None = _array_spec("float64", (None,), optional=True)
    # Always set after construction; None on the wire when ``jpeg`` carries the image.
    pixels: np.ndarray = _array_spec("uint8", (None, None, 3), optional=True)
    camera_matrix: np.ndarray = _array_spec("float64", (3, 3))
    distortion: np.ndarray = _array_spec("float64", (None,))
    distortion_model: str = _choice(*DISTORTION_COEFFICIENTS)
    render_ms: float = 0.0
    jpeg: np.ndarray | None = _array_spec("uint8", (None,), optional=True)

    def __post_init__(self) -> None:
        if self.pixels is not None:
            return
        if self.jpeg is None:
            raise MessageError(f"{self.SCHEMA}: neither pixels nor a JPEG")
        try:
            self.pixels = decode_image(self.jpeg)
        except ValueError as exc:
            raise MessageError(f"{self.SCHEMA}.jpeg: {exc}") from None

    def _not_sent(self) -> frozenset[str]:
        return frozenset({"pixels"}) if self.jpeg is not None else frozenset()

    def for_bus(self, encoding: str, quality: int) -> Image:
        """This image as ``camera.encoding`` says it travels: itself for ``raw``; for
        ``jpeg``, encoded at ``quality`` and its pixels replaced by the JPEG decoded, so that
        the sender holds what every receiver gets."""
        if encoding == "raw":
            return self
        if encoding != "jpeg":
            raise ValueError(f"unknown image encoding {encoding!r}")
        jpeg = encode_jpeg(self.pixels, quality)
        return dataclasses.replace(self, pixels=decode_image(jpeg), jpeg=jpeg)

    def validate(self) -> None:
        super().validate()
        h, w, _ = self.pixels.shape
        if not (8 <= h <= 8192 and 8 <= w <= 8192):
            raise MessageError(f"{self.SCHEMA}.pixels: {w}x{h} is not a plausible image size")
        _check_camera_matrix(f"{self.SCHEMA}.camera_matrix", self.camera_matrix)
        if (why := distortion_count_error(self.distortion_model, len(self.distortion))) is not None:
            raise MessageError(f"{self.SCHEMA}.distortion: {why}")


@dataclass(kw_only=True)
class Matches(Message):
    """Matches between the reference image (desired pose) and the image of tick ``seq``.

    ``desired_xy``, ``current_xy``: (N, 2) float32 ideal pixel coordinates — undistorted: where
    a pinhole camera with the intrinsics ``camera_matrix`` (3, 3) would see the points (x
    right, y down, origin at the centre of the top-left pixel) —, row i a putative
    correspondence, sorted best-first. ``width`` × ``height``: the camera's image.
    ``score``: (N,) float32 Lowe ratio (lower is better). ``inlier``: (N,) bool, kept by the
    robust estimator. ``homography``: (3, 3) float64 mapping desired to current pixels, or None.
    ``keypoints_xy``: (M, 2) float32 all keypoints detected in the current image (ideal
    pixels too).
    ``timings_ms``: per-stage wall time (detect, match, estimate). ``stop_reason``: why the
    estimator stopped (or why there is no model). ``estimator_stats``: its telemetry —
    ``inliers`` always; ``hypotheses`` (samples drawn), ``models_verified``, ``n_star`` and
    ``i_min`` (PROSAC) where the estimator reports them (ours do, OpenCV's do not).
    """

    SCHEMA: ClassVar[str] = "vservo.matches"
    desired_xy: np.ndarray = _array_spec("float32", (None, 2))
    current_xy: np.ndarray = _array_spec("float32", (None, 2))
    score: np.ndarray = _array_spec("float32", (None,))
    inlier: np.ndarray = _array_spec("bool", (None,))
    homography: np.ndarray | None = _array_spec("float64", (3, 3), optional=True)
    keypoints_xy: np.ndarray = _array_spec("float32", (None, 2))
    camera_matrix: np.ndarray = _array_spec("float64", (3, 3))
    width: int = 0
    height: int = 0
    n_reference: int = 0
    detector: str = ""
    estimator: str = ""
    timings_ms: dict[str, float] = field(default_factory=dict)
    stop_reason: str = ""
    estimator_stats: dict[str, float] = field(default_factory=dict)

    def validate(self) -> None:
        super().validate()
        n = self.desired_xy.shape[0]
        if n > MAX_MATCHES:
            raise MessageError(f"{self.SCHEMA}: {n} matches is more than {MAX_MATCHES}")
        for name in ("current_xy", "score", "inlier"):
            if getattr(self, name).shape[0] != n:
                raise MessageError(
                    f"{self.SCHEMA}.{name}: {getattr(self, name).shape[0]} rows, desired_xy has {n}"
                )
        _check_camera_matrix(f"{self.SCHEMA}.camera_matrix", self.camera_matrix)
        if not (8 <= self.width <= 8192 and 8 <= self.height <= 8192):
            raise MessageError(f"{self.SCHEMA}: an image of {self.width}×{self.height} pixels")


@dataclass(kw_only=True)
class ServoError(Message):
    """The servo error of tick ``seq`` (eqs. 5–6 of the paper).

    ``error``: (2N,) float64, e = s − s* in normalised image coordinates, stacked (x, y) per
    feature. ``mean_px``: mean pixel distance between current and desired features.
    ``status``: ``ok`` or ``lost`` (too few inliers: the command is zero). ``servo``: what
    the controller does — ``running`` (servoing), ``paused`` (a zero twist, then nothing,
    until resumed), ``stopped`` (a bound of ``shared.control.safety`` was crossed or the
    pre-flight check failed: ``reason`` says which), ``checking`` (the pre-flight probes).
    """

    SCHEMA: ClassVar[str] = "vservo.servo_error"
    error: np.ndarray = _array_spec("float64", (None,))
    error_norm: float = 0.0
    mean_px: float = 0.0
    n_features: int = 0
    converged: bool = False
    status: str = _choice("ok", "lost")
    servo: str = _choice("running", "paused", "stopped", "checking")
    reason: str = ""
    gain: float = 0.0
    control_ms: float = 0.0


@dataclass(kw_only=True)
class Command(Message):
    """The velocity command computed from the image of tick ``seq``.

    ``model`` ``planar3``: ``values`` (3,) = camera twist (vx m/s, vz m/s, ωy rad/s) in the
    camera frame. ``unicycle``: ``values`` (2,) = (v m/s forward, ω rad/s about the camera's
    y axis, positive turning right). ``camera6``: ``values`` (6,) = the camera twist
    (vx, vy, vz m/s, ωx, ωy, ωz rad/s) in the camera frame (an arm's flange camera).
    """

    SCHEMA: ClassVar[str] = "vservo.command"
    model: str = _choice("planar3", "unicycle", "camera6")
    values: np.ndarray = _array_spec("float64", (None,))

    def validate(self) -> None:
        super().validate()
        want = {"planar3": 3, "unicycle": 2, "camera6": 6}[self.model]
        if self.values.shape != (want,):
            raise MessageError(
                f"{self.SCHEMA}.values: {self.model} takes {want} values, "
                f"got {self.values.shape[0]}"
            )


@dataclass(kw_only=True)
class ServoRequest(Message):
    """A request to the controller: ``resume`` servoing, ``pause`` it (a zero twist, then
    nothing: a teleop may take over), or ``check`` (run the pre-flight probes, then pause).
    ``by``: who asked (``vservo servo``, the ROS 2 topic ``~/enable``)."""

    SCHEMA: ClassVar[str] = "vservo.servo_request"
    action: str = _choice("resume", "pause", "check")
    by: str = ""


@dataclass(kw_only=True)
class PreflightReport(Message):
    """The pre-flight check's result (``shared.control.preflight``): ``passed`` only if
    every axis moved the image as predicted; ``verdicts`` {axis: right, inverted, ignored,
    mis-mounted or unclear}, ``details`` {axis: what was measured and what to change};
    ``failure`` why the check could not finish (empty if it did)."""

    SCHEMA: ClassVar[str] = "vservo.preflight"
    passed: bool = False
    verdicts: dict[str, str] = field(default_factory=dict)
    details: dict[str, str] = field(default_factory=dict)
    failure: str = ""


@dataclass(kw_only=True)
class Status(Message):
    """Periodic status of one service: ``state`` in starting, ready, stopping; ``seq`` the last
    tick it handled (or 0); ``counters`` of handled/published messages; ``rejected`` counts of
    malformed payloads per key. ``loop_age_s``: seconds since the service loop last came back
    for input (0 before it runs): the supervisor's watchdog restarts a service whose loop is
    stuck although its heartbeat thread still sends this. ``notes``: conditions a user should
    know of, e.g. ``{"disk": "low: images no longer recorded"}``. ``episode``: the run of the
    stack the service is in (``Episode``); ``idle``: between two, its loop ended."""

    SCHEMA: ClassVar[str] = "vservo.status"
    service: str = ""
    pid: int = 0
    state: str = _choice("starting", "ready", "stopping", "idle")
    episode: int = 0
    counters: dict[str, int] = field(default_factory=dict)
    rejected: dict[str, int] = field(default_factory=dict)
    loop_age_s: float = 0.0
    notes: dict[str, str] = field(default_factory=dict)

    def validate(self) -> None:
        super().validate()
        if self.loop_age_s < 0:
            raise MessageError(f"{self.SCHEMA}.loop_age_s: {self.loop_age_s} is negative")


@dataclass(kw_only=True)
class Episode(Message):
    """The supervisor's word to the services of a stack that serves one run after another
    (``deploy.supervisor``): ``seq`` is the episode's number, ``args`` {service: its command
    line for the episode, as ``shlex.join`` writes it}. A service named with arguments ends
    the loop of an older episode as it would on a stop and runs the loop of this one, on
    ``Keys.of_episode(seq)``; named with ``""``, it ends its loop and idles. Services not
    named go on."""

    SCHEMA: ClassVar[str] = "vservo.episode"
    args: dict[str, str] = field(default_factory=dict)
