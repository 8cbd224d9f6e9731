"""The campaign's trials: what trial k of a campaign (``spec.Campaign``) draws.

Each concern of a trial draws from a random stream of its own, ``numpy.random.default_rng([seed,
k, *STREAM])``, so that a draw added for one concern or one robot kind never shifts another's:

- a planar robot's start, ``[seed, k]`` (built-in: lateral ±25 cm, depth −50…+20 cm,
  heading ±0.3 rad, the paper's ranges);
- an arm's start, ``[seed, k, 1]`` (built-in: the camera within ±15 cm of the goal camera
  along each of its axes, turned up to 20° about a uniformly random axis);
- the occlusion, ``[seed, k, 2]`` (built-in: with probability ½ a rectangle of up to 30 % of
  the target);
- the image, ``[seed, k, 3]`` (built-in: illumination ×0.5–×1.5, camera noise σ 0–4 grey
  levels, blur σ 0–1.5 px);
- the texture, ``[seed, k, 4]`` (built-in: among real photographs, the packaged astronaut and
  four scikit-image photos).

A planar trial and an arm trial of the same k share the occlusion, the image perturbations
and the texture; every configuration of a robot kind runs the same trials.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from vservo.deploy.bench.campaign.spec import (
    Campaign,
    PerturbationRanges,
    StartRanges,
)
from vservo.deploy.output import write_atomic
from vservo.deploy.results import PoseErrorType
from vservo.shared.config import ASSET_DIR, ConfigError, Scenario, to_toml
from vservo.shared.geometry.frames import homogeneous, pose_vector, target_frame, thetau_rotation
from vservo.shared.geometry.kinematics import ArmPoseError, PlanarPoseError

PHOTOS = ("coffee", "chelsea", "rocket", "camera")

# The random stream of each concern of trial k: default_rng([seed, k, *stream]).
PLANAR_START: tuple[int, ...] = ()
ARM_START = (1,)
OCCLUSION = (2,)
IMAGE = (3,)
TEXTURE = (4,)


def pose_type(campaign: Campaign) -> PoseErrorType:
    """The pose error the runs of ``campaign`` report."""
    return ArmPoseError if campaign.arm else PlanarPoseError


def by_configuration(campaigns: list[Campaign]) -> dict[str, Campaign]:
    """Every configuration of ``campaigns`` → the campaign it belongs to, in their order;
    ``ConfigError`` for a name two of them use."""
    out: dict[str, Campaign] = {}
    for c in campaigns:
        for name in c.configurations:
            if name in out:
                raise ConfigError(f"{c.path}: configuration {name!r} is also in {out[name].path}")
            out[name] = c
    return out


def stream(seed: int, k: int, concern: tuple[int, ...]) -> np.random.Generator:
    """Trial k's random stream of one concern (``PLANAR_START``, ``ARM_START``, …)."""
    return np.random.default_rng([seed, k, *concern])


def photos(folder: Path) -> list[str]:
    """The packaged astronaut and four scikit-image photographs, as a trial's scenario names
    them: the photographs written into ``folder`` (atomically, once), beside the trial
    scenarios that name them, so that a campaign's folder is complete."""
    import cv2
    import skimage.data

    for name in PHOTOS:
        path = folder / f"{name}.png"
        if not path.exists():
            img = getattr(skimage.data, name)()
            if img.ndim == 2:
                img = np.dstack([img] * 3)
            ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            write_atomic(path, png.tobytes())
    return ["astronaut.png", *(f"{name}.png" for name in PHOTOS)]


def assets(campaign: Campaign) -> dict[str, bytes]:
    """The image files a campaign's trials name that are not packaged (its own textures,
    its scenario's target), by the name the trial scenarios give them."""
    files = list(campaign.texture_files())
    if "scenario" in campaign.config.textures:
        files.append(campaign.scenario.resolve(campaign.scenario.target.texture))
    return {f.name: f.read_bytes() for f in files if f.parent != ASSET_DIR}


def textures(campaign: Campaign, folder: Path) -> list[str]:
    """The target textures of ``campaign``'s trials, as their scenarios name them, every file
    written into ``folder``: ``photos`` the five photographs, ``scenario`` its own target,
    and the image files it names."""
    own = assets(campaign)
    for name, data in own.items():
        if not (folder / name).exists():
            write_atomic(folder / name, data)
    names: list[str] = []
    for t in campaign.config.textures:
        if t == "photos":
            names += photos(folder)
        elif t == "scenario":
            names.append(campaign.scenario.resolve(campaign.scenario.target.texture).name)
        else:
            names.append(Path(t).name)
    return names


def planar_start(r: StartRanges, seed: int, k: int) -> tuple[float, float, float]:
    """(x m, z m, θ rad) of trial k's planar start, in the ground frame of the goal."""
    g = stream(seed, k, PLANAR_START)
    return float(g.uniform(*r.x_m)), float(g.uniform(*r.z_m)), float(g.uniform(*r.theta_rad))


def arm_start(r: StartRanges, seed: int, k: int, distance_m: float) -> tuple[float, ...]:
    """cMo (tx, ty, tz m, θu deg) of trial k's arm start: the camera displaced by up to
    ± ``translation_m`` along each axis of the goal camera cd and turned by up to
    ``rotation_deg`` about a uniformly random axis, cMo = (cdTc)⁻¹·cdMo with cdMo = (0, 0,
    ``distance_m``, 0, 0, 0)."""
    g = stream(seed, k, ARM_START)
    half = np.array(r.translation_m)
    t = g.uniform(-half, half, 3)
    axis = g.normal(size=3)
    thetau = axis / np.linalg.norm(axis) * math.radians(g.uniform(0.0, r.rotation_deg))
    cdTc = homogeneous(thetau_rotation(thetau), t)
    cMo = pose_vector(np.linalg.inv(cdTc) @ target_frame(np.eye(4), distance_m))
    return (*(float(v) for v in cMo[:3]), *(float(math.degrees(v)) for v in cMo[3:]))


def occlusion(
    p: PerturbationRanges, seed: int, k: int
) -> tuple[tuple[float, float, float, float], ...]:
    """Trial k's occluders (u0, v0, u1, v1 as fractions of the image): with probability
    ``occlusion_probability`` a rectangle of ``occlusion_area`` of the region
    ``occlusion_within`` (the desired view of the target), aspect ½…2, somewhere inside it."""
    g = stream(seed, k, OCCLUSION)
    if g.random() >= p.occlusion_probability:
        return ()
    ru0, rv0, ru1, rv1 = p.occlusion_within
    width, height = ru1 - ru0, rv1 - rv0
    area = g.uniform(*p.occlusion_area) * width * height
    aspect = g.uniform(0.5, 2.0)
    w, h = min(width, math.sqrt(area * aspect)), min(height, math.sqrt(area / aspect))
    u0, v0 = g.uniform(ru0, ru1 - w), g.uniform(rv0, rv1 - h)
    return ((float(u0), float(v0), float(u0 + w), float(v0 + h)),)


def trial_scenario(
    campaign: Campaign,
    seed: int,
    k: int,
    texture_list: list[str],
    max_iterations: int,
    lossless: bool = False,
) -> str:
    """Scenario TOML of trial k of ``campaign``: its start, perturbations and texture, the
    same for every configuration; the recording's images JPEG, or PNG with ``lossless`` (a
    run that ``vservo replay --check`` can reproduce: ``--keep all``)."""
    sc: Scenario = campaign.scenario
    spec = campaign.config
    if campaign.arm:
        cMo = arm_start(spec.start, seed, k, sc.target.distance_m)
        start = dataclasses.replace(sc.start, cMo=cMo)
    else:
        x, z, th = planar_start(spec.start, seed, k)
        start = dataclasses.replace(sc.start, x_m=x, z_m=z, theta_rad=th)
    image, p = stream(seed, k, IMAGE), spec.perturbations
    texture = texture_list[int(stream(seed, k, TEXTURE).integers(len(texture_list)))]
    sc = dataclasses.replace(
        sc,
        name=f"campaign-{seed}-{k}",
        seed=int(seed * 1000 + k),
        start=start,
        target=dataclasses.replace(sc.target, texture=texture),
        perturbations=dataclasses.replace(
            sc.perturbations,
            illumination=float(image.uniform(*p.illumination)),
            noise_sigma=float(image.uniform(*p.noise_sigma)),
            blur_sigma_px=float(image.uniform(*p.blur_sigma_px)),
            occlusions=occlusion(p, seed, k),
        ),
        # the simulator renders the goal; its files are in the campaign's folder
        features=dataclasses.replace(sc.features, reference_image=""),
        camera=dataclasses.replace(sc.camera, calibration=""),
        run=dataclasses.replace(sc.run, max_iterations=max_iterations),
        recording=dataclasses.replace(
            sc.recording, images="png" if lossless else "jpeg", jpeg_quality=80
        ),
        path="",
    )
    return to_toml(sc)


def trial_file(k: int, campaign: Campaign) -> str:
    """Trial k's scenario file: one per trial and campaign (``trial-K.toml`` of the built-in
    planar campaign, ``trial-K-arm.toml``, ``trial-K-<file stem>.toml``)."""
    return f"trial-{k}-{campaign.key}.toml" if campaign.key else f"trial-{k}.toml"


def stem(k: int, config: str) -> str:
    """The name shared by a run's recording, its services' log and its result."""
    return f"trial-{k}-{config}"
