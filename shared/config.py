"""Scenario and stack settings from TOML files, validated at load.

A scenario (``deploy/scenarios/<name>.toml``) says where the robot starts, what the camera sees
and how features and control are configured. The stack file (``deploy/stack.toml``) says which
services run and how the supervisor restarts them. Every error is a ``ConfigError`` whose
message names the file, the field and the reason; unknown fields are errors too, so a typo
never silently falls back to a default.
"""

from __future__ import annotations

import dataclasses
import json
import math
import tomllib
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "deploy" / "scenarios"
STACK_FILE = Path(__file__).resolve().parent.parent / "deploy" / "stack.toml"
ASSET_DIR = Path(__file__).resolve().parent / "assets"

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration file that cannot be used; the message says file, field and reason."""


class _FieldError(ValueError):
    def __init__(self, path: str, reason: str) -> None:
        super().__init__(f"{path}: {reason}")
        self.path = path
        self.reason = reason


def _require(ok: bool, name: str, reason: str) -> None:
    if not ok:
        raise _FieldError(name, reason)


# ----------------------------------------------------------------------------- scenario
@dataclass(frozen=True)
class RobotConfig:
    """``planar3``: the base follows the camera twist (vx, vz, ωy) — the paper's model.
    ``unicycle``: inputs (v, ω), the camera ``camera_offset_m`` ahead of the wheel axis; lateral
    errors are controllable only with an offset ≠ 0. Limits apply to the camera twist."""

    model: Literal["planar3", "unicycle"] = "planar3"
    camera_offset_m: float = 0.0
    max_linear_mps: float = 0.25
    max_angular_rps: float = 0.6

    def __post_init__(self) -> None:
        _require(self.max_linear_mps > 0, "max_linear_mps", "must be > 0")
        _require(self.max_angular_rps > 0, "max_angular_rps", "must be > 0")
        _require(abs(self.camera_offset_m) <= 2.0, "camera_offset_m", "must be within ±2 m")


@dataclass(frozen=True)
class CameraConfig:
    """Pinhole intrinsics in pixels (principal point in the pixel-centre convention: the
    image centre of a 640×480 camera is (319.5, 239.5)); ``height_m`` above the floor;
    ``renderer``: ``auto`` (EGL when available, else the TinyRenderer), ``egl`` or ``tiny``
    (see ``shared.sim.scene``)."""

    renderer: Literal["auto", "egl", "tiny"] = "auto"
    width: int = 640
    height: int = 480
    fx: float = 600.0
    fy: float = 600.0
    cx: float = 319.5
    cy: float = 239.5
    height_m: float = 0.5

    def __post_init__(self) -> None:
        _require(32 <= self.width <= 4096, "width", "must be 32…4096 pixels")
        _require(32 <= self.height <= 4096, "height", "must be 32…4096 pixels")
        _require(self.fx > 0, "fx", "focal lengths must be > 0")
        _require(self.fy > 0, "fy", "focal lengths must be > 0")
        _require(0 <= self.cx < self.width, "cx", "must lie inside the image (0 ≤ cx < width)")
        _require(0 <= self.cy < self.height, "cy", "must lie inside the image (0 ≤ cy < height)")
        _require(0 < self.height_m < 5, "height_m", "must be 0…5 m")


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
        _require(self.width_m > 0, "width_m", "target size must be > 0")
        _require(self.height_m > 0, "height_m", "target size must be > 0")
        _require(0.1 <= self.distance_m <= 20, "distance_m", "must be 0.1…20 m")


@dataclass(frozen=True)
class PoseConfig:
    """A camera pose relative to the desired one: lateral ``x_m``, forward ``z_m`` (toward the
    target), heading ``theta_rad`` about the camera's y axis (down; positive turns right)."""

    x_m: float = 0.0
    z_m: float = 0.0
    theta_rad: float = 0.0

    def __post_init__(self) -> None:
        _require(abs(self.x_m) <= 5, "x_m", "must be within ±5 m")
        _require(abs(self.z_m) <= 5, "z_m", "must be within ±5 m")
        _require(abs(self.theta_rad) <= math.pi / 2, "theta_rad", "must be within ±π/2")


@dataclass(frozen=True)
class PerturbationConfig:
    """Applied to every current image (never to the reference): ``illumination`` scales every
    pixel (0.6 = the paper's 40 % drop; above 1 saturates), ``noise_sigma`` Gaussian noise in
    grey levels, ``blur_sigma_px`` Gaussian blur, ``occlusions`` rectangles [u0, v0, u1, v1] as
    fractions of the image width and height, filled with grey."""

    illumination: float = 1.0
    noise_sigma: float = 0.0
    blur_sigma_px: float = 0.0
    occlusions: tuple[tuple[float, float, float, float], ...] = ()

    def __post_init__(self) -> None:
        _require(0.05 <= self.illumination <= 3.0, "illumination", "must be 0.05…3")
        _require(0 <= self.noise_sigma <= 100, "noise_sigma", "must be 0…100 grey levels")
        _require(0 <= self.blur_sigma_px <= 20, "blur_sigma_px", "must be 0…20 px")
        for i, (u0, v0, u1, v1) in enumerate(self.occlusions):
            ok = 0 <= u0 < u1 <= 1 and 0 <= v0 < v1 <= 1
            _require(ok, f"occlusions[{i}]", "must be [u0, v0, u1, v1] with 0 ≤ u0 < u1 ≤ 1")


@dataclass(frozen=True)
class FeaturesConfig:
    """Detector, Lowe ratio, robust estimator and its reprojection threshold (pixels).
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
    max_features: int = 1000
    reference_image: str = ""

    def __post_init__(self) -> None:
        _require(0 < self.ratio <= 1, "ratio", "must be in (0, 1]")
        _require(0 < self.threshold_px <= 50, "threshold_px", "must be in (0, 50] px")
        _require(0.5 <= self.confidence < 1, "confidence", "must be in [0.5, 1)")
        _require(1 <= self.max_iterations <= 1_000_000, "max_iterations", "must be 1…1e6")
        _require(10 <= self.max_features <= 100_000, "max_features", "must be 10…100000")


@dataclass(frozen=True)
class ControlConfig:
    """The law V = −λ·L̂⁺·e (paper eq. 6; spec ibvs.md).

    ``interaction``: where L̂ is evaluated (current, desired or mean). ``depth``: Z from the
    desired pose (``desired``) or per point from the homography (``homography``).
    ``gain_mode`` ``adaptive``: λ(‖e‖) = (λ0 − λ∞)·exp(−λ'0·‖e‖/(λ0 − λ∞)) + λ∞ with
    λ0 = ``gain_zero``, λ∞ = ``gain``, λ'0 = ``gain_slope``. ``max_condition``: above this
    condition number of L̂ the pseudo-inverse is damped. Converged when the mean feature error
    stays below ``convergence_px`` for ``convergence_frames`` frames.
    ``features``: ``inliers`` stacks the inlier matches (the paper's); ``transferred`` uses a
    fixed ``grid``×``grid`` set of points on the target in the desired image, mapped into the
    current image by the estimated homography (the same features every frame).
    ``weighting``: ``huber`` or ``tukey`` weights each inlier feature by its transfer residual
    under the homography (robust scale: 1.4826 × median residual), ``none`` the paper's;
    it applies to ``inliers`` only (transferred points have no residual)."""

    gain: float = 1.0
    # Defaults chosen by the campaign (docs/benchmarks.md, "Robustness campaign"): adaptive
    # gain and transferred features converged in every trial, in 11 % and 7 % fewer
    # iterations than the paper's constant gain and stacked inliers on the same 100 trials.
    gain_mode: Literal["constant", "adaptive"] = "adaptive"
    gain_zero: float = 2.0
    gain_slope: float = 30.0
    interaction: Literal["current", "desired", "mean"] = "desired"
    depth: Literal["desired", "homography"] = "desired"
    max_condition: float = 1e4
    min_features: int = 6
    convergence_px: float = 0.5
    convergence_frames: int = 3
    features: Literal["inliers", "transferred"] = "transferred"
    grid: int = 5
    weighting: Literal["none", "huber", "tukey"] = "none"

    def __post_init__(self) -> None:
        _require(0 < self.gain <= 20, "gain", "must be in (0, 20]")
        _require(2 <= self.grid <= 20, "grid", "must be 2…20 points a side")
        _require(self.gain_zero >= self.gain, "gain_zero", "λ0 must be ≥ gain (λ∞)")
        _require(self.gain_slope > 0, "gain_slope", "must be > 0")
        _require(self.max_condition > 1, "max_condition", "must be > 1")
        _require(self.min_features >= 2, "min_features", "must be ≥ 2 (3 DOF need 2 points)")
        _require(self.convergence_px > 0, "convergence_px", "must be > 0")
        _require(self.convergence_frames >= 1, "convergence_frames", "must be ≥ 1")


@dataclass(frozen=True)
class RunConfig:
    """``lockstep``: the simulator advances one tick of ``dt_s`` when the command for the
    current frame arrives, re-sending the state every ``resend_s`` meanwhile (deterministic).
    ``realtime``: ticks at ``rate_hz`` with the latest command, zero velocity when it is older
    than ``stale_command_s``. ``vservo run`` gives up after ``timeout_s`` in all, or when no
    new frame has come through the loop for ``stall_timeout_s``."""

    mode: Literal["lockstep", "realtime"] = "lockstep"
    max_iterations: int = 300
    dt_s: float = 0.1
    rate_hz: float = 10.0
    stale_command_s: float = 0.5
    resend_s: float = 2.0
    timeout_s: float = 600.0
    stall_timeout_s: float = 30.0

    def __post_init__(self) -> None:
        _require(self.stall_timeout_s > self.resend_s, "stall_timeout_s", "must exceed resend_s")
        _require(1 <= self.max_iterations <= 1_000_000, "max_iterations", "must be 1…1e6")
        _require(0 < self.dt_s <= 1, "dt_s", "must be in (0, 1] s")
        _require(0 < self.rate_hz <= 200, "rate_hz", "must be in (0, 200] Hz")
        _require(0 < self.stale_command_s <= 10, "stale_command_s", "must be in (0, 10] s")
        _require(0.05 <= self.resend_s <= 60, "resend_s", "must be 0.05…60 s")
        _require(self.timeout_s > 0, "timeout_s", "must be > 0 s")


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
        _require(1 <= self.jpeg_quality <= 100, "jpeg_quality", "must be 1…100")
        _require(0 <= self.min_free_mb <= 1e9, "min_free_mb", "must be 0…1e9")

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
    features: FeaturesConfig = field(default_factory=FeaturesConfig)
    control: ControlConfig = field(default_factory=ControlConfig)
    run: RunConfig = field(default_factory=RunConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    path: str = ""

    def __post_init__(self) -> None:
        _require(bool(self.name.strip()), "name", "must not be empty")
        _require(0 <= self.seed < 2**63, "seed", "must be a non-negative 64-bit integer")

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

    def check_files(self) -> None:
        """Raise ``ConfigError`` if a file the scenario names does not exist."""
        where = self.path or self.name
        named = {
            "target.texture": self.target.texture,
            "features.reference_image": self.features.reference_image,
        }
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
                values[name] = _build(hints[name], merged, name)
            except _FieldError as exc:
                raise ConfigError(f"{where}: {exc.path}: {exc.reason}") from None
        changed = dataclasses.replace(self, **values)
        changed.check_files()
        return changed


# ----------------------------------------------------------------------------- stack
@dataclass(frozen=True)
class ServiceConfig:
    """How the supervisor runs one service: ``restart`` policy (``on-failure`` restarts after
    a non-zero exit or a signal, ``always`` after any exit, ``never``), at most
    ``max_restarts`` times, waiting ``backoff_s`` doubled per restart up to ``backoff_max_s``;
    ``ready_timeout_s`` to show its liveliness token. ``nice``: scheduling niceness (0…19);
    services off the critical path (the recorder) run nicer so they use idle CPU only.
    ``watchdog_s``: a ready service whose loop has not come back for input for this long, or
    whose heartbeat has stopped for this long, is hung: killed and restarted like one that
    died (0: never)."""

    restart: Literal["on-failure", "always", "never"] = "on-failure"
    max_restarts: int = 5
    backoff_s: float = 0.5
    backoff_max_s: float = 5.0
    ready_timeout_s: float = 60.0
    nice: int = 0
    watchdog_s: float = 5.0

    def __post_init__(self) -> None:
        _require(0 <= self.nice <= 19, "nice", "must be 0…19")
        _require(0 <= self.max_restarts <= 1000, "max_restarts", "must be 0…1000")
        _require(0 <= self.backoff_s <= self.backoff_max_s, "backoff_s", "must be 0…backoff_max_s")
        _require(self.ready_timeout_s > 0, "ready_timeout_s", "must be > 0")
        _require(
            self.watchdog_s == 0 or 2.0 <= self.watchdog_s <= 3600,
            "watchdog_s",
            "must be 0 (off) or 2…3600 s (the heartbeat comes every second)",
        )


@dataclass(frozen=True)
class StackConfig:
    """The services to start, in stages: the services of one stage start together, the next
    stage once all of them are ready (the simulator last, so no tick is lost); each service
    with its restart policy."""

    stages: tuple[tuple[str, ...], ...] = (
        ("recorder", "camera", "features", "controller"),
        ("simulator",),
    )
    services: dict[str, ServiceConfig] = field(default_factory=dict)
    path: str = ""

    def __post_init__(self) -> None:
        from shared.keys import ALL_SERVICES as SERVICES

        names = self.order
        for name in names:
            _require(name in SERVICES, "stages", f"unknown service {name!r}")
        _require(len(set(names)) == len(names), "stages", "lists a service twice")
        for name in self.services:
            _require(name in names, f"services.{name}", "is not in any stage")

    @property
    def order(self) -> tuple[str, ...]:
        return tuple(name for stage in self.stages for name in stage)

    def policy(self, name: str) -> ServiceConfig:
        return self.services.get(name, ServiceConfig())


# ----------------------------------------------------------------------------- loading
def _convert(tp: Any, value: Any, path: str) -> Any:
    origin = typing.get_origin(tp)
    if dataclasses.is_dataclass(tp) and isinstance(tp, type):
        return _build(tp, value, path)
    if origin is Literal:
        choices = typing.get_args(tp)
        _require(value in choices, path, f"{value!r} is not one of {', '.join(map(str, choices))}")
        return value
    if tp is bool:
        _require(isinstance(value, bool), path, f"expected true or false, got {value!r}")
        return value
    if tp is int:
        _require(
            isinstance(value, int) and not isinstance(value, bool),
            path,
            f"expected an integer, got {value!r}",
        )
        return value
    if tp is float:
        ok = isinstance(value, int | float) and not isinstance(value, bool)
        _require(ok, path, f"expected a number, got {value!r}")
        try:
            number = float(value)
        except OverflowError:  # an integer literal beyond any float
            raise _FieldError(path, "is out of range for a number") from None
        _require(math.isfinite(number), path, f"{value} is not finite")
        return number
    if tp is str:
        _require(isinstance(value, str), path, f"expected a string, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        _require(isinstance(value, list | tuple), path, f"expected a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_convert(args[0], v, f"{path}[{i}]") for i, v in enumerate(value))
        _require(len(value) == len(args), path, f"expected {len(args)} values, got {len(value)}")
        return tuple(
            _convert(a, v, f"{path}[{i}]") for i, (a, v) in enumerate(zip(args, value, strict=True))
        )
    if origin is dict:
        _, vt = typing.get_args(tp)
        _require(isinstance(value, dict), path, "expected a table")
        return {k: _convert(vt, v, f"{path}.{k}") for k, v in value.items()}
    raise TypeError(f"unsupported config type {tp!r}")


def _build(cls: type[T], data: Any, path: str) -> T:
    prefix = f"{path}." if path else ""
    _require(isinstance(data, dict), path or "(top level)", "expected a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls) if f.name != "path"}  # type: ignore[arg-type]
    unknown = sorted(set(data) - names)
    _require(
        not unknown,
        f"{prefix}{unknown[0] if unknown else ''}",
        f"unknown field (known: {', '.join(sorted(names))})",
    )
    required = [
        f.name
        for f in dataclasses.fields(cls)  # type: ignore[arg-type]
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    for name in required:
        _require(name in data, f"{prefix}{name}", "required field is missing")
    kwargs = {k: _convert(hints[k], v, f"{prefix}{k}") for k, v in data.items()}
    try:
        return cls(**kwargs)
    except _FieldError as exc:
        raise _FieldError(f"{prefix}{exc.path}", exc.reason) from None


def _load(cls: type[T], path: Path) -> T:
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read ({exc})") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: not valid TOML ({exc})") from None
    try:
        obj = _build(cls, data, "")
    except _FieldError as exc:
        raise ConfigError(f"{path}: {exc.path}: {exc.reason}") from None
    return dataclasses.replace(obj, path=str(path))  # type: ignore[type-var]


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | float):
        return repr(value)
    if isinstance(value, str):
        return json.dumps(value, ensure_ascii=False)  # a JSON string is a TOML basic string
    if isinstance(value, list | tuple):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    raise TypeError(f"cannot write {value!r} as TOML")


def to_toml(obj: Any) -> str:
    """A config dataclass (``Scenario``, …) as TOML that loads back to an equal object
    (``path`` is left out): what a recording keeps of the scenario it ran."""
    top, sections = [], []
    for f in dataclasses.fields(obj):
        if f.name == "path":
            continue
        value = getattr(obj, f.name)
        if dataclasses.is_dataclass(value):
            lines = [f"[{f.name}]"]
            for g in dataclasses.fields(value):
                v = getattr(value, g.name)
                if isinstance(v, dict):
                    raise TypeError(f"{f.name}.{g.name}: nested tables are not written")
                lines.append(f"{g.name} = {_toml_value(v)}")
            sections.append("\n".join(lines))
        else:
            top.append(f"{f.name} = {_toml_value(value)}")
    return "\n".join(top) + "\n\n" + "\n\n".join(sections) + "\n"


def scenario_from_toml(text: str, where: str = "(recorded scenario)") -> Scenario:
    """Parse and validate scenario TOML text; raise ``ConfigError`` naming ``where``."""
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{where}: not valid TOML ({exc})") from None
    try:
        return _build(Scenario, data, "")
    except _FieldError as exc:
        raise ConfigError(f"{where}: {exc.path}: {exc.reason}") from None


def scenario_path(name_or_path: str) -> Path:
    """A scenario name (``paper-exp1``) or a path to a TOML file."""
    p = Path(name_or_path)
    if p.suffix == ".toml" or "/" in name_or_path:
        return p
    return SCENARIO_DIR / f"{name_or_path}.toml"


def scenario_names() -> list[str]:
    return sorted(p.stem for p in SCENARIO_DIR.glob("*.toml"))


def load_scenario(name_or_path: str) -> Scenario:
    """Load and validate a scenario by name or path; raise ``ConfigError``."""
    path = scenario_path(name_or_path)
    if not path.exists() and path.parent == SCENARIO_DIR:
        raise ConfigError(f"{path}: no such scenario (known: {', '.join(scenario_names())})")
    scenario = _load(Scenario, path)
    scenario.check_files()
    return scenario


def load_stack(path: str | Path = STACK_FILE) -> StackConfig:
    """Load and validate the stack file; raise ``ConfigError``."""
    return _load(StackConfig, Path(path))
