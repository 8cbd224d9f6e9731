"""A campaign file: a scenario and the ``[campaign]`` section that says how its Monte Carlo
study varies it — the ranges its starts are drawn from, the perturbation ranges, the target
textures, and the configurations compared (each a list of ``--set`` overrides). The
built-in campaigns are such files (``deploy/campaigns/planar.toml``, ``arm.toml``); a user's
is their own scenario with the section added (docs/campaigns.md).

    [campaign]
    scenario = "paper-exp1"       # the scenario studied (name or file); "" (default): this
                                  # file's own sections
    textures = ["scenario"]       # "scenario" (its own target), "photos" (the astronaut and
                                  # four scikit-image photographs), or image files
    [campaign.start]              # planar robots: absolute ranges in the goal's ground frame
    x_m = [-0.25, 0.25]
    z_m = [-0.5, 0.2]
    theta_rad = [-0.3, 0.3]
    # an arm: translation_m = [0.15, 0.15, 0.15] (± along the goal camera's axes),
    #         rotation_deg = 20.0 (at most, about a uniformly random axis)
    [campaign.perturbations]
    illumination = [0.5, 1.5]
    noise_sigma = [0.0, 4.0]
    blur_sigma_px = [0.0, 1.5]
    occlusion_probability = 0.5
    occlusion_area = [0.05, 0.3]   # of occlusion_within's area
    occlusion_within = [0.125, 0.125, 0.875, 0.875]   # u0, v0, u1, v1: the target's view
    [campaign.configurations]
    default = []
    slow = ["control.gain=0.3"]

Everything is validated at load: ranges, the start fields of the robot kind, every
configuration's overrides applied to the scenario.
"""

from __future__ import annotations

import dataclasses
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from vservo.deploy.catalogue import HERE, load_scenario
from vservo.shared.config import ConfigError, Scenario
from vservo.shared.config.toml import FieldError, build, require
from vservo.shared.runtime import parse_overrides

CAMPAIGN_DIR = HERE / "campaigns"
BUILTIN = ("planar", "arm")  # the packaged campaigns, in the order their configurations list
PLANAR_START_FIELDS = ("x_m", "z_m", "theta_rad")
ARM_START_FIELDS = ("translation_m", "rotation_deg")
TEXTURE_WORDS = ("scenario", "photos")


def _range(value: tuple[float, float], name: str, lo: float = -1e9, hi: float = 1e9) -> None:
    a, b = value
    require(lo <= a <= b <= hi, name, f"must be [low, high] with {lo:g} ≤ low ≤ high ≤ {hi:g}")


@dataclass(frozen=True)
class StartRanges:
    """Where trial starts are drawn: a planar robot's ``x_m``, ``z_m`` (m) and ``theta_rad``
    uniformly in these [low, high] ranges (the goal's ground frame); an arm's camera moved by
    up to ± ``translation_m`` along each axis of the goal camera and turned by up to
    ``rotation_deg`` about a uniformly random axis."""

    x_m: tuple[float, float] = (-0.25, 0.25)
    z_m: tuple[float, float] = (-0.5, 0.2)
    theta_rad: tuple[float, float] = (-0.3, 0.3)
    translation_m: tuple[float, float, float] = (0.15, 0.15, 0.15)
    rotation_deg: float = 20.0

    def __post_init__(self) -> None:
        _range(self.x_m, "x_m", -5.0, 5.0)
        _range(self.z_m, "z_m", -5.0, 5.0)
        _range(self.theta_rad, "theta_rad", -3.2, 3.2)
        require(all(0 <= t <= 2 for t in self.translation_m), "translation_m", "must be 0…2 m")
        require(0 <= self.rotation_deg <= 180, "rotation_deg", "must be 0…180")


@dataclass(frozen=True)
class PerturbationRanges:
    """Per trial: the illumination gain, the camera noise σ (grey levels) and the blur σ (px)
    uniformly in their ranges; with ``occlusion_probability`` one rectangle of
    ``occlusion_area`` (a fraction range) of the region ``occlusion_within`` (u0, v0, u1, v1
    as fractions of the image: where the target is seen from the goal), inside it."""

    illumination: tuple[float, float] = (0.5, 1.5)
    noise_sigma: tuple[float, float] = (0.0, 4.0)
    blur_sigma_px: tuple[float, float] = (0.0, 1.5)
    occlusion_probability: float = 0.5
    occlusion_area: tuple[float, float] = (0.05, 0.3)
    occlusion_within: tuple[float, float, float, float] = (0.125, 0.125, 0.875, 0.875)

    def __post_init__(self) -> None:
        _range(self.illumination, "illumination", 0.01, 10.0)
        _range(self.noise_sigma, "noise_sigma", 0.0, 100.0)
        _range(self.blur_sigma_px, "blur_sigma_px", 0.0, 20.0)
        require(0 <= self.occlusion_probability <= 1, "occlusion_probability", "must be 0…1")
        _range(self.occlusion_area, "occlusion_area", 0.0, 1.0)
        u0, v0, u1, v1 = self.occlusion_within
        inside = 0 <= u0 < u1 <= 1 and 0 <= v0 < v1 <= 1
        require(inside, "occlusion_within", "must be u0 < u1, v0 < v1 within 0…1")


@dataclass(frozen=True)
class CampaignConfig:
    """The ``[campaign]`` section (see the module's docstring)."""

    scenario: str = ""
    textures: tuple[str, ...] = ("scenario",)
    start: StartRanges = field(default_factory=StartRanges)
    perturbations: PerturbationRanges = field(default_factory=PerturbationRanges)
    configurations: dict[str, tuple[str, ...]] = field(default_factory=lambda: {"default": ()})

    def __post_init__(self) -> None:
        require(bool(self.textures), "textures", "must name at least one texture")
        require(bool(self.configurations), "configurations", "must name at least one")
        for name in self.configurations:
            ok = bool(name) and all(c.isalnum() or c in "-_" for c in name)
            require(ok, f"configurations.{name}", "names are letters, digits, - and _")


@dataclass(frozen=True)
class Campaign:
    """A loaded campaign file: its ``key`` (what its trial files are named by: "" for the
    built-in planar campaign, ``arm``, or the file's stem), the ``scenario`` it studies, its
    ``[campaign]`` section and the file it came from."""

    key: str
    scenario: Scenario
    config: CampaignConfig
    path: Path

    @property
    def arm(self) -> bool:
        return self.scenario.robot.model == "arm"

    @property
    def configurations(self) -> dict[str, list[str]]:
        return {n: list(o) for n, o in self.config.configurations.items()}

    def texture_files(self) -> list[Path]:
        """The image files its ``textures`` name (not the words ``scenario`` and ``photos``),
        resolved beside the campaign file."""
        return [self.path.parent / t for t in self.config.textures if t not in TEXTURE_WORDS]


def _fail(path: Path, where: str, why: str) -> ConfigError:
    return ConfigError(f"{path}: {where}: {why}")


def load_campaign(path: str | Path, key: str | None = None) -> Campaign:
    """Load and validate a campaign file; ``ConfigError`` naming the file, the field and the
    reason."""
    path = Path(path).resolve()
    try:
        data = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise ConfigError(f"{path}: no such file") from None
    except (OSError, UnicodeDecodeError, tomllib.TOMLDecodeError) as exc:
        raise ConfigError(f"{path}: cannot read ({exc})") from None
    section = data.pop("campaign", None)
    if not isinstance(section, dict):
        raise ConfigError(f"{path}: no [campaign] section (docs/campaigns.md says what it holds)")
    try:
        cfg = build(CampaignConfig, section, "campaign")
    except FieldError as exc:
        raise _fail(path, exc.path, exc.reason) from None
    if cfg.scenario:
        if data:
            raise _fail(path, "campaign.scenario", "names the scenario: no other section here")
        named = cfg.scenario
        scenario_path = path.parent / named if named.endswith(".toml") else named
        scenario = load_scenario(scenario_path)
    else:
        try:
            scenario = build(Scenario, data, "")
        except FieldError as exc:
            raise _fail(path, exc.path, exc.reason) from None
        scenario = dataclasses.replace(scenario, path=str(path))
        scenario.check_files()
        scenario = scenario.with_calibration()
    _check(path, scenario, cfg, section)
    return Campaign(key if key is not None else path.stem, scenario, cfg, path)


def _check(path: Path, sc: Scenario, cfg: CampaignConfig, section: dict[str, Any]) -> None:
    if sc.camera.source != "sim":
        raise _fail(
            path, "camera.source", "a campaign runs in simulation: the scenario's camera is 'sim'"
        )
    given = set(section.get("start", {}))
    wrong = ARM_START_FIELDS if sc.robot.model != "arm" else PLANAR_START_FIELDS
    if bad := sorted(given & set(wrong)):
        kind = "an arm" if sc.robot.model == "arm" else "a planar robot"
        raise _fail(path, f"campaign.start.{bad[0]}", f"is not a start range of {kind}")
    for texture in cfg.textures:
        if texture not in TEXTURE_WORDS and not (path.parent / texture).is_file():
            raise _fail(path, "campaign.textures", f"no file {path.parent / texture}")
    for name, overrides in cfg.configurations.items():
        try:
            sc.with_overrides(**parse_overrides(list(overrides)))
        except ConfigError as exc:
            raise _fail(path, f"campaign.configurations.{name}", str(exc)) from None


def builtin() -> list[Campaign]:
    """The packaged campaigns."""
    return [load_campaign(CAMPAIGN_DIR / f"{n}.toml", "" if n == "planar" else n) for n in BUILTIN]


def builtin_names() -> list[str]:
    """The configurations of the packaged campaigns, read without validating them."""
    names: list[str] = []
    for n in BUILTIN:
        data = tomllib.loads((CAMPAIGN_DIR / f"{n}.toml").read_text(encoding="utf-8"))
        names += list(data["campaign"]["configurations"])
    return names
