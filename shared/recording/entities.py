"""The entity paths of a run's recording, spelled once: the recorder writes them, and the
reader, replay, the report and the viewer read them.

Timelines: ``frame`` (sequence: the simulator tick of the message) and ``sim_time``
(duration: the tick's simulated time). Both come from the message, never from arrival time.

Entity tree (pixels: x right, y down, origin at the centre of the top-left pixel):
    scenario                          the effective scenario as TOML (static)
    meta/recording                    what wrote the recording (static): ``format`` (this
                                      layout's number, ``FORMAT``), ``vservo`` (the version),
                                      ``mode`` (lockstep, realtime), ``images`` (how camera
                                      images are stored: raw, png, jpeg) and ``bus_encoding``
                                      (how they travelled: raw, jpeg — then the very bytes)
    meta/camera                       intrinsics fx, fy, cx, cy, width, height and the lens:
                                      distortion_model, distortion (static; again if a ROS 2
                                      camera's camera_info says otherwise than the scenario)
    reference/image                   the desired view (static, PNG); …/keypoints, …/target
    camera                            placed right of the reference in the composite view
    camera/image                      current image (raw, PNG or JPEG: ``[recording]``)
    camera/stamp_s                    its stamp (s), exactly (the sim_time timeline is in ns)
    camera/image/keypoints            every current keypoint (drawn where the lens put it:
                                      the matches' ideal pixels distorted back)
    camera/image/inliers, …/outliers  matched points kept / rejected by the estimator
    camera/image/target               the target outline transferred by the estimated H
    matches/inliers, matches/outliers lines from reference to current points (composite view)
    servo/error                       the feature error vector e = s − s* (normalised, 2N)
    servo/error_norm, servo/mean_px, servo/n_features, servo/n_inliers, servo/gain
    command/<component>               velocity command (m/s, rad/s)
    pose/x_m, pose/z_m, pose/theta_rad  true pose = pose error (ΔTx, ΔTz, Δθy) from the simulator
                                      (an arm: pose/tx_m … pose/tuz_rad, cdMc as t and θu)
    twist/<component>                 twist applied in the previous tick
    joints/q<i>_rad, joints/dq<i>_rps an arm's joint positions and velocities (i = 1…7)
    top/target, top/goal              top-down view (x right, forward up: 2D (x, −z), metres)
    top/path, top/heading             each frame's camera position and heading arrow
    world                             3D, the desired camera's frame (RDF: x right, y down, z
                                      forward, metres); world/target its outline,
    world/goal, world/camera          the desired and the current camera (Transform3D + Pinhole)
    world/arm                         an arm's links: base, joints, flange, camera (LineStrips3D)
    timing/<stage>_ms                 per-stage wall time
    control/preflight                 the pre-flight check's report (text log)
    estimator/<stat>, estimator/stop_reason   robust estimator telemetry
    services/<name>                   status changes and restarts (text log)
"""

from __future__ import annotations

from vservo.shared.geometry.kinematics import ArmPoseError, PlanarPoseError

FRAME, SIM_TIME = "frame", "sim_time"  # the timelines

# The recording layout's number: raised whenever an entity, a timeline or a meaning changes,
# so that a reader never misreads a recording of another layout. 1: before it was written.
FORMAT = 2
SCENARIO = "scenario"
CAMERA_META = "meta/camera"
RECORDING_META = "meta/recording"
# The roots of the tree: each view of the default layout shows one (``writer.blueprint``).
REFERENCE_ROOT = "reference"
CAMERA = "camera"
MATCH_LINES = "matches"  # matches/inliers, matches/outliers
SERVO = "servo"
COMMAND = "command"
POSE = "pose"
TWIST = "twist"
JOINTS = "joints"
TIMING = "timing"
ESTIMATOR = "estimator"
TOP = "top"
WORLD = "world"
SERVICES = "services"

REFERENCE = f"{REFERENCE_ROOT}/image"
REFERENCE_KEYPOINTS = f"{REFERENCE}/keypoints"
REFERENCE_TARGET = f"{REFERENCE}/target"
IMAGE = f"{CAMERA}/image"
STAMP = f"{CAMERA}/stamp_s"
KEYPOINTS = f"{IMAGE}/keypoints"
INLIERS = f"{IMAGE}/inliers"
OUTLIERS = f"{IMAGE}/outliers"
TARGET = f"{IMAGE}/target"
SERVO_ERROR = f"{SERVO}/error"
ERROR_NORM = f"{SERVO}/error_norm"
MEAN_PX = f"{SERVO}/mean_px"
N_FEATURES = f"{SERVO}/n_features"
N_INLIERS = f"{SERVO}/n_inliers"
GAIN = f"{SERVO}/gain"
STOP_REASON = f"{ESTIMATOR}/stop_reason"
PREFLIGHT = "control/preflight"
TOP_TARGET = f"{TOP}/target"
TOP_GOAL = f"{TOP}/goal"
TOP_PATH = f"{TOP}/path"
TOP_HEADING = f"{TOP}/heading"
WORLD_TARGET = f"{WORLD}/target"
WORLD_GOAL = f"{WORLD}/goal"
WORLD_CAMERA = f"{WORLD}/camera"
WORLD_ARM = f"{WORLD}/arm"

CAMERA6_NAMES = ("vx_mps", "vy_mps", "vz_mps", "wx_rps", "wy_rps", "wz_rps")
COMMAND_NAMES = {
    "planar3": ("vx_mps", "vz_mps", "wy_rps"),
    "unicycle": ("v_mps", "w_rps"),
    "camera6": CAMERA6_NAMES,
}
TWIST_NAMES = ("vx_mps", "vz_mps", "wy_rps")
POSE_NAMES = PlanarPoseError.NAMES
ARM_POSE_NAMES = ArmPoseError.NAMES
JOINT_NAMES = tuple(f"q{i}_rad" for i in range(1, 8))
JOINT_VELOCITY_NAMES = tuple(f"dq{i}_rps" for i in range(1, 8))


def pose_names(size: int) -> tuple[str, ...]:
    """The pose components of a state whose pose has ``size`` values (3 planar, 6 an arm)."""
    return POSE_NAMES if size == 3 else ARM_POSE_NAMES


def twist_names(size: int) -> tuple[str, ...]:
    """The twist components of a state whose twist has ``size`` values."""
    return TWIST_NAMES if size == 3 else CAMERA6_NAMES


def joint(component: str) -> str:
    """``joints/<component>``: an arm's joint position or velocity (``JOINT_NAMES``,
    ``JOINT_VELOCITY_NAMES``)."""
    return f"{JOINTS}/{component}"


def command(component: str) -> str:
    """``command/<component>``: one velocity component (``COMMAND_NAMES``)."""
    return f"{COMMAND}/{component}"


def pose(component: str) -> str:
    """``pose/<component>``: the true pose (``POSE_NAMES``)."""
    return f"{POSE}/{component}"


def twist(component: str) -> str:
    """``twist/<component>``: the twist applied in the previous tick (``TWIST_NAMES``)."""
    return f"{TWIST}/{component}"


def timing(stage: str) -> str:
    """``timing/<stage>_ms``: a stage's wall time in ms."""
    return f"{TIMING}/{stage}_ms"


def estimator(stat: str) -> str:
    """``estimator/<stat>``: robust estimator telemetry."""
    return f"{ESTIMATOR}/{stat}"


def subtree(entity: str) -> str:
    """The query of ``entity`` and everything under it, as a view's contents say it."""
    return f"/{entity}/**"


def service(name: str) -> str:
    """``services/<name>``: a service's status changes."""
    return f"{SERVICES}/{name}"
