"""The campaign's trials: the controller configurations compared, and what trial k draws.

Each concern of a trial draws from a random stream of its own, ``numpy.random.default_rng([seed,
k, *STREAM])``, so that a draw added for one concern or one robot kind never shifts another's:

- a planar robot's start, ``[seed, k]``: lateral ±25 cm, depth −50…+20 cm, heading ±0.3 rad
  (the paper's ranges);
- an arm's start, ``[seed, k, 1]``: the camera within ±15 cm of the goal camera along each of
  its axes, turned up to 20° about a uniformly random axis;
- the occlusion, ``[seed, k, 2]``: with probability ½ a rectangle of up to 30 % of the target;
- the image, ``[seed, k, 3]``: illumination ×0.5–×1.5, camera noise σ 0–4 grey levels, blur σ
  0–1.5 px;
- the texture, ``[seed, k, 4]``: among real photographs (the packaged astronaut and four
  scikit-image photos).

A planar trial and an arm trial of the same k share the occlusion, the image perturbations
and the texture; every configuration of a robot kind runs the same trials.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from vservo.deploy.catalogue import load_scenario
from vservo.deploy.output import write_atomic
from vservo.deploy.results import PoseErrorType
from vservo.shared.config import Scenario, to_toml
from vservo.shared.geometry.frames import homogeneous, pose_vector, target_frame, thetau_rotation
from vservo.shared.geometry.kinematics import ArmPoseError, PlanarPoseError

BASE_SCENARIO = "paper-exp1"
ARM_SCENARIO = "arm-visp-tutorial"
PHOTOS = ("coffee", "chelsea", "rocket", "camera")
# Controller choices, as scenario overrides of the product's defaults
# ("default": adaptive gain, transferred features, L̂ at the desired pose, no weighting).
# "paper" is the paper's law; each other entry changes one choice of the paper's law, so
# that every choice is compared against the same reference (M-estimator weights apply to
# stacked inliers only).
PAPER = ['control.features="inliers"', 'control.gain_mode="constant"']
WIDE_ANGLE = "[-0.25, 0.0, 0.0, 0.0, 0.0]"  # plumb_bob: a wide-angle webcam's k1
UNICYCLE = ['robot.model="unicycle"', "robot.camera_offset_m=0.1"]
CONFIGURATIONS: dict[str, list[str]] = {
    "default": [],
    "paper": PAPER,
    "transferred": [*PAPER, 'control.features="transferred"'],
    "huber": [*PAPER, 'control.weighting="huber"'],
    "tukey": [*PAPER, 'control.weighting="tukey"'],
    "L-current": [*PAPER, 'control.interaction="current"'],
    "L-mean": [*PAPER, 'control.interaction="mean"'],
    "adaptive-gain": [*PAPER, 'control.gain_mode="adaptive"'],
    # A differential-drive robot, camera 10 cm ahead of the wheel axis: its own law (the
    # default for a unicycle), and the IBVS law through the robot Jacobian for comparison.
    "unicycle": UNICYCLE,
    # The default law in a cluttered room: walls, furniture and distractor posters around
    # and behind the target (shared.sim.room), outliers from the background and a second plane.
    "cluttered": ['world.room="cluttered"'],
    "unicycle-ibvs": [*PAPER, *UNICYCLE, 'control.law="ibvs"'],
    # A wide-angle lens (k1 = −0.25): the pipeline undistorts the points through the camera's
    # calibration ("lens"), or the camera has the lens and no calibration says so
    # ("lens-uncorrected": the points stay where the lens put them); the same on the unicycle.
    "lens": [f"camera.distortion={WIDE_ANGLE}"],
    "lens-uncorrected": [f"perturbations.distortion={WIDE_ANGLE}"],
    "unicycle-lens": [*UNICYCLE, f"camera.distortion={WIDE_ANGLE}"],
    "unicycle-lens-uncorrected": [*UNICYCLE, f"perturbations.distortion={WIDE_ANGLE}"],
    # A Franka Panda with the camera on its flange (6-DOF law), on its own trials: starts
    # around ViSP's tutorial goal, the same perturbations and textures as the planar trials.
    "arm": [],
}
ARM_CONFIGURATIONS = frozenset({"arm"})

# The random stream of each concern of trial k: default_rng([seed, k, *stream]).
PLANAR_START: tuple[int, ...] = ()
ARM_START = (1,)
OCCLUSION = (2,)
IMAGE = (3,)
TEXTURE = (4,)


def is_arm(config: str) -> bool:
    """Whether configuration ``config`` servoes the arm (its own trials and pose error)."""
    return config in ARM_CONFIGURATIONS


def pose_type(config: str) -> PoseErrorType:
    """The pose error a run of configuration ``config`` reports."""
    return ArmPoseError if is_arm(config) else PlanarPoseError


def stream(seed: int, k: int, concern: tuple[int, ...]) -> np.random.Generator:
    """Trial k's random stream of one concern (``PLANAR_START``, ``ARM_START``, …)."""
    return np.random.default_rng([seed, k, *concern])


def textures(folder: Path) -> list[str]:
    """The campaign's target textures, as a trial's scenario names them: the packaged
    astronaut and four scikit-image photographs, written into ``folder`` (atomically, once),
    beside the trial scenarios that name them, so that a campaign's folder is complete."""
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


def planar_start(seed: int, k: int) -> tuple[float, float, float]:
    """(x m, z m, θ rad) of trial k's planar start, in the ground frame of the goal."""
    g = stream(seed, k, PLANAR_START)
    return float(g.uniform(-0.25, 0.25)), float(g.uniform(-0.5, 0.2)), float(g.uniform(-0.3, 0.3))


def arm_start(seed: int, k: int, distance_m: float) -> tuple[float, ...]:
    """cMo (tx, ty, tz m, θu deg) of trial k's arm start: the camera displaced by up to
    ±15 cm along each axis of the goal camera cd and turned by up to 20° about a uniformly
    random axis, cMo = (cdTc)⁻¹·cdMo with cdMo = (0, 0, ``distance_m``, 0, 0, 0)."""
    g = stream(seed, k, ARM_START)
    t = g.uniform(-0.15, 0.15, 3)
    axis = g.normal(size=3)
    thetau = axis / np.linalg.norm(axis) * math.radians(g.uniform(0.0, 20.0))
    cdTc = homogeneous(thetau_rotation(thetau), t)
    cMo = pose_vector(np.linalg.inv(cdTc) @ target_frame(np.eye(4), distance_m))
    return (*(float(v) for v in cMo[:3]), *(float(math.degrees(v)) for v in cMo[3:]))


def occlusion(seed: int, k: int) -> tuple[tuple[float, float, float, float], ...]:
    """Trial k's occluders (u0, v0, u1, v1 as fractions of the image): with probability ½ a
    rectangle of up to 30 % of the desired view of the target (which spans about u, v ∈
    [0.125, 0.875]), somewhere inside it."""
    g = stream(seed, k, OCCLUSION)
    if g.random() >= 0.5:
        return ()
    area = g.uniform(0.05, 0.3) * 0.75 * 0.75
    aspect = g.uniform(0.5, 2.0)
    w, h = min(0.75, math.sqrt(area * aspect)), min(0.75, math.sqrt(area / aspect))
    u0, v0 = g.uniform(0.125, 0.875 - w), g.uniform(0.125, 0.875 - h)
    return ((float(u0), float(v0), float(u0 + w), float(v0 + h)),)


def trial_scenario(
    seed: int, k: int, texture_list: list[str], max_iterations: int, arm: bool = False
) -> str:
    """Scenario TOML of trial k: the same perturbations and texture for every configuration,
    the start of a planar robot or (``arm``) of an arm."""
    sc: Scenario = load_scenario(ARM_SCENARIO if arm else BASE_SCENARIO)
    if arm:
        start = dataclasses.replace(sc.start, cMo=arm_start(seed, k, sc.target.distance_m))
    else:
        x, z, th = planar_start(seed, k)
        start = dataclasses.replace(sc.start, x_m=x, z_m=z, theta_rad=th)
    image = stream(seed, k, IMAGE)
    texture = texture_list[int(stream(seed, k, TEXTURE).integers(len(texture_list)))]
    sc = dataclasses.replace(
        sc,
        name=f"campaign-{seed}-{k}",
        seed=int(seed * 1000 + k),
        start=start,
        target=dataclasses.replace(sc.target, texture=texture),
        perturbations=dataclasses.replace(
            sc.perturbations,
            illumination=float(image.uniform(0.5, 1.5)),
            noise_sigma=float(image.uniform(0.0, 4.0)),
            blur_sigma_px=float(image.uniform(0.0, 1.5)),
            occlusions=occlusion(seed, k),
        ),
        run=dataclasses.replace(sc.run, max_iterations=max_iterations),
        recording=dataclasses.replace(sc.recording, images="jpeg", jpeg_quality=80),
    )
    return to_toml(sc)


def trial_file(k: int, arm: bool) -> str:
    """Trial k's scenario file: one per trial for the planar robots, one for the arm."""
    return f"trial-{k}-arm.toml" if arm else f"trial-{k}.toml"


def stem(k: int, config: str) -> str:
    """The name shared by a run's recording, its services' log and its result."""
    return f"trial-{k}-{config}"
