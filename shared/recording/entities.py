"""The entity paths of a run's recording, spelled once: the recorder writes them, and the
reader, replay, the report and the viewer read them.

Timelines: ``frame`` (sequence: the simulator tick of the message) and ``sim_time``
(duration: the tick's simulated time). Both come from the message, never from arrival time.

Entity tree (pixels: x right, y down, origin at the centre of the top-left pixel):
    scenario                          the effective scenario as TOML (static)
    meta/camera                       intrinsics fx, fy, cx, cy, width, height and the lens:
                                      distortion_model, distortion (static; again if a ROS 2
                                      camera's camera_info says otherwise than the scenario)
    reference/image                   the desired view (static); …/keypoints, …/target
    camera                            placed right of the reference in the composite view
    camera/image                      current image (raw, PNG or JPEG: ``[recording]``)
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

FRAME, SIM_TIME = "frame", "sim_time"  # the timelines

SCENARIO = "scenario"
CAMERA_META = "meta/camera"
REFERENCE = "reference/image"
REFERENCE_KEYPOINTS = "reference/image/keypoints"
REFERENCE_TARGET = "reference/image/target"
CAMERA = "camera"
IMAGE = "camera/image"
KEYPOINTS = "camera/image/keypoints"
INLIERS = "camera/image/inliers"
OUTLIERS = "camera/image/outliers"
TARGET = "camera/image/target"
MATCH_LINES = "matches"  # matches/inliers, matches/outliers
SERVO_ERROR = "servo/error"
ERROR_NORM = "servo/error_norm"
MEAN_PX = "servo/mean_px"
N_FEATURES = "servo/n_features"
N_INLIERS = "servo/n_inliers"
GAIN = "servo/gain"
STOP_REASON = "estimator/stop_reason"
PREFLIGHT = "control/preflight"
TOP_TARGET = "top/target"
TOP_GOAL = "top/goal"
TOP_PATH = "top/path"
TOP_HEADING = "top/heading"
WORLD = "world"
WORLD_TARGET = "world/target"
WORLD_GOAL = "world/goal"
WORLD_CAMERA = "world/camera"
WORLD_ARM = "world/arm"

CAMERA6_NAMES = ("vx_mps", "vy_mps", "vz_mps", "wx_rps", "wy_rps", "wz_rps")
COMMAND_NAMES = {
    "planar3": ("vx_mps", "vz_mps", "wy_rps"),
    "unicycle": ("v_mps", "w_rps"),
    "camera6": CAMERA6_NAMES,
}
TWIST_NAMES = ("vx_mps", "vz_mps", "wy_rps")
POSE_NAMES = ("x_m", "z_m", "theta_rad")
ARM_POSE_NAMES = ("tx_m", "ty_m", "tz_m", "tux_rad", "tuy_rad", "tuz_rad")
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
    return f"joints/{component}"


def command(component: str) -> str:
    """``command/<component>``: one velocity component (``COMMAND_NAMES``)."""
    return f"command/{component}"


def pose(component: str) -> str:
    """``pose/<component>``: the true pose (``POSE_NAMES``)."""
    return f"pose/{component}"


def twist(component: str) -> str:
    """``twist/<component>``: the twist applied in the previous tick (``TWIST_NAMES``)."""
    return f"twist/{component}"


def timing(stage: str) -> str:
    """``timing/<stage>_ms``: a stage's wall time in ms."""
    return f"timing/{stage}_ms"


def estimator(stat: str) -> str:
    """``estimator/<stat>``: robust estimator telemetry."""
    return f"estimator/{stat}"


def service(name: str) -> str:
    """``services/<name>``: a service's status changes."""
    return f"services/{name}"
