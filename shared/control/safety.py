"""The bounds of servoing: what stops a robot that does not get closer, that wanders off or
whose image error grows, and what keeps its command from stepping.

nav2's controller server fails a goal when its progress checker sees the robot move less
than a radius within a time allowance (SimpleProgressChecker: 0.5 m in 10 s). A visual servo
measures progress in the image instead: the mean feature error must fall by a fraction of
itself within a window. Two more bounds catch a law that diverges while the error still
moves (a wrong lens, a wrong sign): the distance the camera travels against the distance its
start implies, and the growth of the error against its first value. Each returns the reason
when it is crossed; the controller then stops (``shared.control.session``).

Times are the frames' stamps (s); errors mean pixel distances; speeds the camera twist's
linear part (m/s), in the current camera frame.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from vservo.shared.config import Scenario

MIN_START_DISTANCE_M = 0.1  # the travel bound of a start nearer than this is this one's
# The growth bound of a first error below this share of the image's width is this share's:
# a pose-based law (the unicycle's) backs off before it approaches, and its error grows by
# the view's turn meanwhile (up to 265 px at 640 px from a 43 px start, measured).
MIN_START_ERROR_WIDTH = 0.1
PROGRESS_FLOOR = 2.0  # × convergence_px: an error this small is progress enough


class ProgressChecker:
    """Fails when the error has not fallen by ``fraction`` within ``window_s``: the baseline
    moves to every frame whose error is at least that much below it (or below ``floor_px``:
    near the goal the error only wavers), and the check fails once the baseline is older than
    the window (nav2's SimpleProgressChecker, with the image error for the distance). While
    the error rises the baseline rises with it, keeping its time: a law that backs off before
    it approaches (the unicycle's) makes progress as it comes back down, and a stall — the
    error flat — is found a window after the last fall."""

    def __init__(self, fraction: float, window_s: float, floor_px: float) -> None:
        self.fraction, self.window_s, self.floor_px = fraction, window_s, floor_px
        self._baseline: tuple[float, float] | None = None  # (t_s, error_px)

    def reset(self) -> None:
        self._baseline = None

    def update(self, t_s: float, error_px: float) -> str | None:
        if self._baseline is None or error_px <= self.floor_px:
            self._baseline = (t_s, error_px)
            return None
        t0, e0 = self._baseline
        if error_px <= (1.0 - self.fraction) * e0:
            self._baseline = (t_s, error_px)
            return None
        if error_px > e0:  # progress counts from the peak, the stall from the last fall
            self._baseline = (t0, error_px)
        if t_s - t0 > self.window_s:
            return (
                f"no progress: the feature error has not fallen {self.fraction:.0%} in "
                f"{t_s - t0:.1f} s (now {error_px:.1f} px, {max(e0, error_px):.1f} px at most "
                f"since; run.progress_fraction = {self.fraction:g} within "
                f"run.progress_window_s = {self.window_s:g})"
            )
        return None


class TravelBound:
    """Fails when the camera has travelled more than ``factor`` × the distance of its start
    from the goal (at least ``MIN_START_DISTANCE_M``; the distance counts the turn as well,
    ``shared.control.session.ServoSession.start_distance``): a law that drives back and
    forth, or away, while its error still changes."""

    def __init__(self, factor: float) -> None:
        self.factor = factor
        self.travelled_m = 0.0
        self.start_m: float | None = None

    def reset(self) -> None:
        self.travelled_m, self.start_m = 0.0, None

    def start(self, distance_m: float) -> None:
        """The start's distance from the goal (m), as the first frame's pose puts it."""
        if self.start_m is None and math.isfinite(distance_m):
            self.start_m = distance_m

    def update(self, speed_mps: float, dt_s: float) -> str | None:
        self.travelled_m += abs(speed_mps) * max(0.0, dt_s)
        if self.start_m is None:
            return None
        limit = self.factor * max(self.start_m, MIN_START_DISTANCE_M)
        if self.travelled_m > limit:
            return (
                f"wandering: the camera has travelled {self.travelled_m:.2f} m from a start "
                f"{self.start_m:.2f} m (turn included) from the goal (run.max_travel_factor = "
                f"{self.factor:g}: at most {limit:.2f} m)"
            )
        return None


class ErrorGrowth:
    """Fails when the error grows past ``factor`` × its first value (at least
    ``MIN_START_ERROR_WIDTH`` of the image's width)."""

    def __init__(self, factor: float) -> None:
        self.factor = factor
        self.first_px: float | None = None

    def reset(self) -> None:
        self.first_px = None

    def update(self, error_px: float, width_px: float) -> str | None:
        if self.first_px is None:
            self.first_px = error_px
            return None
        limit = self.factor * max(self.first_px, MIN_START_ERROR_WIDTH * width_px)
        if error_px > limit:
            return (
                f"diverging: the feature error grew to {error_px:.1f} px from {self.first_px:.1f} "
                f"px (run.max_error_growth = {self.factor:g}: at most {limit:.1f} px)"
            )
        return None


class AccelerationLimit:
    """Each component of the command changes by at most ``rates`` (per second) × the time
    since the last one, the whole change scaled as one so that its direction is kept (a
    stop — ``reset`` — is immediate). ``rates``: (n,) m/s² and rad/s² per component."""

    def __init__(self, rates: tuple[float, ...]) -> None:
        self.rates = np.asarray(rates, dtype=np.float64)
        self.last = np.zeros(len(rates))

    def reset(self) -> None:
        self.last = np.zeros(len(self.rates))

    def __call__(self, values: np.ndarray, dt_s: float) -> np.ndarray:
        values = np.asarray(values, dtype=np.float64)
        if values.shape != self.rates.shape:
            raise ValueError(f"a command of {self.rates.shape[0]} components, got {values.shape}")
        step = values - self.last
        allowed = self.rates * max(0.0, dt_s)
        with np.errstate(divide="ignore", invalid="ignore"):
            ratio = np.where(step != 0, np.abs(step) / allowed, 0.0)
        worst = float(np.max(ratio)) if ratio.size else 0.0
        out = values if worst <= 1.0 else self.last + step / worst
        self.last = out.copy()
        return out


@dataclass
class Bounds:
    """The three bounds of a run, from ``[run]`` and the convergence threshold."""

    progress: ProgressChecker
    travel: TravelBound
    growth: ErrorGrowth

    @classmethod
    def of(cls, scenario: Scenario) -> Bounds:
        run = scenario.run
        floor = PROGRESS_FLOOR * scenario.control.convergence_px
        return cls(
            ProgressChecker(run.progress_fraction, run.progress_window_s, floor),
            TravelBound(run.max_travel_factor),
            ErrorGrowth(run.max_error_growth),
        )

    def reset(self) -> None:
        self.progress.reset()
        self.travel.reset()
        self.growth.reset()

    def update(
        self, t_s: float, error_px: float, width_px: float, speed_mps: float, dt_s: float
    ) -> str | None:
        """The first bound crossed by a frame at ``t_s`` with mean error ``error_px`` in an
        image ``width_px`` wide, after ``dt_s`` at the camera speed ``speed_mps``; None while
        all hold."""
        reasons = (
            self.travel.update(speed_mps, dt_s),
            self.growth.update(error_px, width_px),
            self.progress.update(t_s, error_px),
        )
        return next((r for r in reasons if r is not None), None)
