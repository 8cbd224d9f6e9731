"""The pre-flight check: before servoing, move the robot a little along each axis its model
commands, then back, and compare the image motion seen with the one the camera model and the
mounting predict. A base that turns the wrong way, ignores an axis or carries its camera
elsewhere than the scenario says is found here, before the law would drive it off.

For each axis (planar3: lateral vx, forward vz, turn ωy; unicycle: forward v, turn ω; arm:
the six components of the camera twist): hold still ``SETTLE_S`` (the last frames give the
image "before"), command ``PROBE_M`` (linear) or ``PROBE_RAD`` (angular) over ``PROBE_S`` —
a centimetre, half a degree, at a crawl —, hold still again ("after"), and
come back the same way. The image motion is that of the target grid points
(``shared.control.servo.target_grid``) through the frames' homographies; the prediction is
L·V·t at the "before" points (``shared.control.interaction``, depths from the homography).
With d the measured and p the predicted displacements (2M,), r = d·p / p·p and the residual
ρ = |d − r·p| / |p|:

- ``right``: 0.5 ≤ r ≤ 2 and ρ ≤ 0.5;
- ``inverted``: r ≤ −0.5 and ρ ≤ 0.5 (the axis moves the other way);
- ``ignored``: |d| ≤ 0.25·|p| (the base did not follow: a differential base's lateral axis);
- ``mis-mounted``: driving forward moves the camera more than 10° off its optical axis —
  the camera does not look along the base's forward axis —, naming the field and the angle
  the motion implies;
- ``unclear``: anything else (a target lost, an image that moved some other way).

The check passes only if every axis is ``right``. What sub-degree probes cannot tell: where
along the base the camera sits. At a target a metre away, the sideways slide of the camera
that a turn about an axle 10 cm behind it adds is a pixel against the turn's ten, in the
same direction (the classic translation–rotation ambiguity of a fronto-parallel plane): an
offset wrong by 20 cm scales the turn's motion (1.2×) rather than changing its shape.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from vservo.shared.config import Scenario
from vservo.shared.control.features import Camera, Lost, PointFeatures
from vservo.shared.control.interaction import PLANAR3_COLUMNS
from vservo.shared.control.servo import Frame, target_grid
from vservo.shared.geometry.homography import transfer
from vservo.shared.geometry.kinematics import camera_twist

# The linear probes' length (m): at a target a metre away, 5 mm forward grows the image by a
# pixel at its corners, which a real-time loop resolved with residuals of 0.4–0.7 of the
# prediction; 1 cm, with 0.15.
PROBE_M = 0.01
PROBE_RAD = math.radians(0.5)  # the angular probes' angle
PROBE_S = 0.5  # each probe's duration (s): 2 cm/s, 1°/s
SETTLE_S = 0.5  # held still before each probe and after it
MEASURE_FRAMES = 3  # the last frames of a settle give its image
GRID = 7  # grid points a side
RIGHT = (0.5, 2.0)
MAX_RESIDUAL = 0.5
IGNORED = 0.25
YAW_TOLERANCE_RAD = math.radians(10.0)  # a camera turned further than this on its base

VERDICTS = ("right", "inverted", "ignored", "mis-mounted", "unclear")
_AXES = {
    "planar3": ("lateral", "forward", "turn"),
    "unicycle": ("forward", "turn"),
    "camera6": ("vx", "vy", "vz", "ωx", "ωy", "ωz"),
}
_ANGULAR = {"turn", "ωx", "ωy", "ωz"}


@dataclass
class AxisResult:
    """One axis's verdict, the measured over the predicted motion (``ratio``), the
    residual, and what to change when it is not right (``fix``)."""

    verdict: str
    ratio: float
    residual: float
    fix: str = ""

    def text(self) -> str:
        out = (
            f"{self.verdict} (moved {self.ratio:+.2f}× the prediction, "
            f"residual {self.residual:.2f})"
        )
        return f"{out}: {self.fix}" if self.fix else out


@dataclass
class PreflightResult:
    """``axes``: {axis: its result}, in the order probed; ``passed`` only if all are right."""

    axes: dict[str, AxisResult] = field(default_factory=dict)
    failure: str = ""  # why the check could not finish (the target lost, …)

    @property
    def passed(self) -> bool:
        return not self.failure and all(a.verdict == "right" for a in self.axes.values())

    @property
    def summary(self) -> str:
        if self.failure:
            return self.failure
        return "; ".join(f"{name} {a.verdict}" for name, a in self.axes.items())


class Preflight:
    """The probe sequence as a state machine over frames: ``step(frame, dt)`` returns the
    command for the frame, None once the check is over (``result``). ``doing`` says what it
    is doing, for the servo state."""

    def __init__(self, scenario: Scenario) -> None:
        robot = scenario.robot
        self.scenario = scenario
        self.model = robot.command_model
        self.axes = _AXES[self.model]
        self.n = len(robot.command_limits)
        self._result = PreflightResult()
        self._axis = 0
        self._phase = "settle"  # settle → probe → after → back → home (the next's settle)
        self._elapsed = 0.0
        self._frames: list[np.ndarray] = []  # grid points of this settle's frames
        self._before: np.ndarray | None = None
        self._after: np.ndarray | None = None
        self.doing = "pre-flight check: holding still"
        self._grid: tuple[np.ndarray, np.ndarray] | None = None  # (desired grid, K)

    def result(self) -> PreflightResult:
        return self._result

    # ------------------------------------------------------------------ the sequence
    def _probe(self, sign: float) -> np.ndarray:
        axis = self.axes[self._axis]
        amount = PROBE_RAD if axis in _ANGULAR else PROBE_M
        values = np.zeros(self.n)
        values[self._axis] = sign * amount / PROBE_S
        return values

    def _points(self, frame: Frame) -> np.ndarray | None:
        """The target grid in this frame (ideal pixels), through its homography."""
        H, lens = frame.H, frame.lens
        if H is None:
            return None
        if self._grid is None or not np.array_equal(self._grid[1], lens.K):
            self._grid = (target_grid(self.scenario, lens.K, GRID), lens.K)
        points = transfer(H, self._grid[0])
        return points if np.all(np.isfinite(points)) else None

    def step(self, frame: Frame, dt: float) -> np.ndarray | None:
        """The command for ``frame``, ``dt`` seconds after the last one. Per axis: the image
        ``before`` (the last axis's ``home``), the probe, the image ``after``, the probe back,
        the image at ``home``."""
        if self._axis >= len(self.axes) or self._result.failure:
            return None
        points = self._points(frame)
        if points is None:
            self._result.failure = f"the target was lost during the check ({self.axes[self._axis]})"
            return None
        self._elapsed += dt
        if self._phase in ("probe", "back"):
            if self._elapsed < PROBE_S:
                return self._probe(+1.0 if self._phase == "probe" else -1.0)
            self._phase, self._elapsed = ("after" if self._phase == "probe" else "home"), 0.0
            return np.zeros(self.n)
        self._frames = (self._frames + [points])[-MEASURE_FRAMES:]
        if self._elapsed < SETTLE_S or len(self._frames) < MEASURE_FRAMES:
            return np.zeros(self.n)
        seen = np.median(np.stack(self._frames), axis=0)
        self._frames, self._elapsed = [], 0.0
        axis = self.axes[self._axis]
        if self._phase == "after":
            self._after, self._phase = seen, "back"
            self.doing = f"pre-flight check: {axis} back"
            return self._probe(-1.0)
        if self._phase == "home":
            assert self._before is not None and self._after is not None
            self._result.axes[axis] = self._judge(self._before, self._after, seen, frame)
            self._axis += 1
            if self._axis >= len(self.axes):
                return None
        self._before, self._phase = seen, "probe"
        self.doing = f"pre-flight check: probing {self.axes[self._axis]}"
        return self._probe(+1.0)

    # ------------------------------------------------------------------ the verdict
    def _twist(self, values: np.ndarray) -> np.ndarray:
        """The 6-DOF camera twist of a command (a unicycle's through J, ``camera_twist``)."""
        if self.model == "camera6":
            return values.copy()
        twist = np.zeros(6)
        planar = camera_twist(self.model, values, self.scenario.robot.camera_offset_m)
        twist[list(PLANAR3_COLUMNS)] = planar
        return twist

    def _interaction(self, points: np.ndarray, frame: Frame) -> np.ndarray:
        """L (2M, 6), pixels per m or rad, of the grid points at ``points`` (ideal pixels):
        the point features' (``shared.control.features.Camera``), their depths from the
        frame's homography, or the target plane's where it gives none."""
        assert self._grid is not None and frame.H is not None
        grid, K = self._grid
        distance = self.scenario.target.distance_m
        features = Camera(K, distance, "homography").features(grid, points, frame.H)
        if isinstance(features, Lost):
            features = Camera(K, distance, "desired").features(grid, points, frame.H)
        assert isinstance(features, PointFeatures)
        L = features.interaction("current")
        L[0::2] *= K[0, 0]  # normalised → pixels
        L[1::2] *= K[1, 1]
        return L

    def _judge(
        self, before: np.ndarray, after: np.ndarray, home: np.ndarray, frame: Frame
    ) -> AxisResult:
        """The verdict on one axis from the grid points ``before``, ``after`` the probe and
        back ``home``: both legs count (d = (after − before) − (home − after)), against twice
        the probe's predicted motion."""
        axis = self.axes[self._axis]
        d = (2 * after - before - home).reshape(-1)
        L = 2 * self._interaction(before, frame)  # pixels per (m or rad), both legs
        command = self._probe(+1.0) * PROBE_S
        p = L @ self._twist(command)
        pp = float(p @ p)
        ratio = float(d @ p) / pp
        residual = float(np.linalg.norm(d - ratio * p)) / math.sqrt(pp)
        moved = float(np.linalg.norm(d)) / math.sqrt(pp)
        if ratio <= -RIGHT[0] and residual <= MAX_RESIDUAL:
            return AxisResult("inverted", ratio, residual, self._inverted_fix(axis))
        if moved <= IGNORED:
            return AxisResult("ignored", ratio, residual, self._ignored_fix(axis))
        mounted = self._mounting(axis, d, L, command)
        if mounted is not None:
            return AxisResult("mis-mounted", ratio, residual, mounted)
        if RIGHT[0] <= ratio <= RIGHT[1] and residual <= MAX_RESIDUAL:
            return AxisResult("right", ratio, residual)
        why = "the image moved otherwise than any mounting predicts: check the lens calibration"
        return AxisResult("unclear", ratio, residual, why)

    def _inverted_fix(self, axis: str) -> str:
        if self.scenario.ros2.enabled:
            return (
                f"the base moves {axis} the other way: check the base driver's sign "
                "convention (REP-103) and ros2.camera_rpy_rad"
            )
        return f"the robot moves {axis} the other way than it is commanded"

    def _ignored_fix(self, axis: str) -> str:
        if self.model == "planar3" and axis == "lateral":
            return (
                "the base does not move sideways: a differential base needs "
                "robot.model = 'unicycle' (and robot.holonomic = false)"
            )
        return f"the robot did not move {axis}: is the base enabled and listening on cmd_vel?"

    def _mounting(self, axis: str, d: np.ndarray, L: np.ndarray, command: np.ndarray) -> str | None:
        """A mounting that explains the measured motion ``d`` of a planar robot's forward
        probe better than the scenario's: a camera looking ψ to the right of the base's
        forward axis moves as length·(cos ψ·Lvz − sin ψ·Lvx) (the two patterns are far apart:
        the image's growth and its slide). None if ψ is within ``YAW_TOLERANCE_RAD`` or the
        fit does not hold."""
        if axis != "forward" or self.model == "camera6":
            return None
        length = float(command[0] if self.model == "unicycle" else command[1])
        basis = np.column_stack([L[:, 2] * length, L[:, 0] * length])  # vz, vx
        (a, b), *_ = np.linalg.lstsq(basis, d, rcond=None)
        yaw = math.atan2(-b, a)
        if abs(yaw) <= YAW_TOLERANCE_RAD or not self._fits(d, basis @ (a, b)):
            return None
        where = "ros2.camera_rpy_rad" if self.scenario.ros2.enabled else "its mounting"
        side = "right" if yaw > 0 else "left"
        return (
            f"driving forward moves the camera {abs(math.degrees(yaw)):.0f}° off its "
            f"optical axis: it looks {side} of the base's forward axis ({where})"
        )

    @staticmethod
    def _fits(d: np.ndarray, model: np.ndarray) -> bool:
        scale = float(np.linalg.norm(model))
        return scale > 0 and float(np.linalg.norm(d - model)) / scale <= MAX_RESIDUAL
