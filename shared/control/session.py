"""What the controller does with each frame: servo, hold paused, stop at a bound, or probe
the robot's axes before servoing — one command, or none, per frame.

``ServoSession`` builds the law (``shared.control.servo.ServoController``) for the camera of
the first frame (its K and image size: the matches are in that camera's ideal pixels), and
wraps it in the servo states of ``shared.messages.ServoError.servo``:

- ``running``: the law's command, its changes limited by the robot's accelerations
  (``shared.control.safety.AccelerationLimit``), within the bounds of
  ``shared.control.safety.Bounds``; crossing one stops servoing.
- ``paused`` and ``stopped``: one zero command, then none, so that the robot holds still and
  a teleop may take over; ``resume`` starts again from the current pose (the bounds too).
- ``checking``: the pre-flight probes (``shared.control.preflight``); a failed check stops
  servoing with what it found, a passed one goes on to servo (or pauses, for ``check``).

Times are the frames' stamps (s); a frame re-sent with an older stamp counts one period.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from vservo.shared.config import Scenario
from vservo.shared.control.preflight import Preflight, PreflightResult
from vservo.shared.control.safety import AccelerationLimit, Bounds
from vservo.shared.control.servo import Frame, ServoController, ServoOutput
from vservo.shared.geometry.frames import rotation_thetau
from vservo.shared.geometry.homography import euclidean_homography, homography_pose
from vservo.shared.geometry.kinematics import camera_twist


@dataclass(frozen=True)
class Decision:
    """What to do with a frame: ``command`` to send (None: send nothing), the law's
    ``output`` (its error, convergence, …), the ``servo`` state and why (``reason``)."""

    command: np.ndarray | None
    output: ServoOutput
    servo: str
    reason: str


class ServoSession:
    """The controller's state between frames (see the module docstring)."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        robot = scenario.robot
        self.model = robot.command_model
        self.limit = AccelerationLimit(robot.accelerations)
        self.bounds = Bounds.of(scenario)
        self.servo: ServoController | None = None
        self._hold_sent = False  # the zero command of a pause or a stop has gone out
        self._last_stamp: float | None = None
        self.preflight: Preflight | None = None
        self.checked: PreflightResult | None = None  # the last pre-flight check's result
        self._after_check = "running"
        self.state = "paused" if scenario.starts_paused else "running"
        self.reason = "started paused: resume to servo" if self.state == "paused" else ""
        if scenario.run.start == "check":
            self._begin_check("paused")
        elif self.state == "running" and scenario.run.preflight:
            self._begin_check("running")

    # ------------------------------------------------------------------ requests
    def request(self, action: str, by: str = "") -> np.ndarray | None:
        """``resume``, ``pause`` or ``check``; the zero command to send at once (a pause
        while moving), or None."""
        who = f" ({by})" if by else ""
        if action == "pause":
            moving = self.state in ("running", "checking")
            self._hold("paused", f"paused{who}")
            self._hold_sent = moving  # the zero command goes out now, not with a frame
            return np.zeros(len(self.scenario.robot.command_limits)) if moving else None
        if action == "check":
            self._begin_check("paused")
        elif action == "resume" and self.state != "running":
            if self.scenario.run.preflight and (self.checked is None or not self.checked.passed):
                self._begin_check("running")
            else:
                self._start()
        return None

    def _begin_check(self, then: str) -> None:
        self.preflight = Preflight(self.scenario)
        self._after_check = then
        self.state, self.reason = "checking", "pre-flight check"
        self._hold_sent = False
        self.limit.reset()

    def _start(self) -> None:
        self.state, self.reason = "running", ""
        self.bounds.reset()
        self.limit.reset()
        if self.servo is not None:
            self.servo.monitor.reset()

    def _hold(self, state: str, reason: str) -> None:
        self.state, self.reason = state, reason
        self._hold_sent = False
        self.preflight = None
        self.limit.reset()

    # ------------------------------------------------------------------ frames
    def _dt(self, stamp: float) -> float:
        run = self.scenario.run
        last, self._last_stamp = self._last_stamp, stamp
        if last is None or not stamp > last:
            return run.period_s
        return min(stamp - last, run.stale_command_s)

    def _speed(self, values: np.ndarray) -> float:
        """The camera's linear speed (m/s) under the command ``values``."""
        if self.model == "camera6":
            return float(np.linalg.norm(values[:3]))
        twist = camera_twist(self.model, values, self.scenario.robot.camera_offset_m)
        return float(np.hypot(twist[0], twist[1]))

    def start_distance(self, frame: Frame) -> float | None:
        """How far from the goal the camera is (m), from the frame's homography and the
        target plane's known distance d*: the camera's distance |t| and its rotation θ as
        the arc d*·θ it sweeps over the target (a turn in place is a distance to travel
        too: the camera of an arm that turns about its optical axis retreats and comes
        back); None without a homography."""
        if frame.H is None:
            return None
        distance = self.scenario.target.distance_m
        He = euclidean_homography(frame.H, frame.lens.K)
        T = None if He is None else homography_pose(He, distance)
        if T is None:
            return None
        angle = float(np.linalg.norm(rotation_thetau(T[:3, :3])))
        return float(np.linalg.norm(T[:3, 3])) + distance * angle

    def step(self, frame: Frame) -> Decision:
        """The decision for one frame."""
        if self.servo is None or self.servo.lens != frame.lens:
            if self.servo is not None:  # a camera that changed mid-run is not this law's
                self._hold("stopped", "the camera's intrinsics changed during the run")
            self.servo = ServoController(self.scenario, frame.lens)
        dt = self._dt(frame.stamp)
        out = self.servo.step(frame.desired_xy, frame.current_xy, frame.inlier, frame.H)
        if self.state == "checking" and self.preflight is not None:
            return self._check(frame, out, dt)
        if self.state != "running":
            return self._holding(out)
        if out.status == "lost":
            self.limit.reset()
            return Decision(out.values, out, "running", out.reason)
        values = self.limit(out.values, dt)
        if (distance := self.start_distance(frame)) is not None:
            self.bounds.travel.start(distance)
        assert out.mean_px is not None
        crossed = self.bounds.update(
            frame.stamp, out.mean_px, frame.lens.width, self._speed(values), dt
        )
        if crossed is not None:
            self._hold("stopped", crossed)
            return self._holding(out)
        return Decision(values, out, "running", out.reason)

    def _holding(self, out: ServoOutput) -> Decision:
        """Paused or stopped: a zero command once, then none."""
        command = None if self._hold_sent else np.zeros_like(out.values)
        self._hold_sent = True
        return Decision(command, _not_converged(out), self.state, self.reason)

    def _check(self, frame: Frame, out: ServoOutput, dt: float) -> Decision:
        assert self.preflight is not None
        command = self.preflight.step(frame, dt)
        if command is not None:
            return Decision(command, _not_converged(out), "checking", self.preflight.doing)
        self.checked = self.preflight.result()
        self.preflight = None
        if not self.checked.passed:
            self._hold("stopped", f"pre-flight check failed: {self.checked.summary}")
        elif self._after_check == "running":
            self._start()
        else:
            self._hold("paused", f"pre-flight check passed: {self.checked.summary}")
        return self._holding(out) if self.state != "running" else self.step_after_check(out)

    def step_after_check(self, out: ServoOutput) -> Decision:
        """The first frame after a passed check: hold still this once (the law's command
        comes with the next frame, from rest)."""
        return Decision(np.zeros_like(out.values), _not_converged(out), "running", "")


def _not_converged(out: ServoOutput) -> ServoOutput:
    """``out`` as reported while the law does not drive the robot: not converged."""
    return replace(out, converged=False) if out.converged else out
