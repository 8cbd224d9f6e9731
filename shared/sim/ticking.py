"""When the simulated robot (or a replay) ticks, and with which command: the tick policy as a
pure object over an injectable clock, so that its rules are tested in milliseconds with a fake
clock instead of on the wall clock.

Lockstep: publish state(k), wait for command(k); while waiting, re-send state(k) every
``resend_s`` so that a restarted downstream service picks the run up again, and the robot
holds still. Real time: tick every ``dt`` seconds with the latest command, and with zero
velocity once that command is older than ``stale_command_s`` — its age counted from the tick
of the frame it was computed from, so a command delayed on the network never drives the robot
late; a command for a frame not yet rendered is refused.

Times are seconds of ``clock`` (``time.monotonic`` by default).
"""

from __future__ import annotations

import time
from collections.abc import Callable

import numpy as np

Clock = Callable[[], float]


class Lockstep:
    """The re-send rule of one frame at a time."""

    def __init__(self, resend_s: float, clock: Clock = time.monotonic) -> None:
        self.resend_s = resend_s
        self._clock = clock
        self._first = self._last = clock()

    def sent_new(self) -> None:
        """A new frame went out: its wait starts now."""
        self._first = self._last = self._clock()

    def sent_again(self) -> None:
        self._last = self._clock()

    def timeout(self) -> float:
        """Seconds until the frame is due to be re-sent (0: now)."""
        return max(0.0, self._last + self.resend_s - self._clock())

    def resend_due(self) -> bool:
        return self._clock() - self._last >= self.resend_s

    def waiting_s(self) -> float:
        """Seconds since the frame first went out."""
        return self._clock() - self._first


class RealTime:
    """Fixed-rate ticks of ``dt`` seconds with the latest fresh command."""

    def __init__(
        self, dt: float, stale_command_s: float, zero: np.ndarray, clock: Clock = time.monotonic
    ) -> None:
        self.dt, self.stale_command_s = dt, stale_command_s
        self._zero = np.asarray(zero, dtype=np.float64)
        self._clock = clock
        self._next = clock() + dt
        self._latest: tuple[float, np.ndarray] | None = None  # (as of when, command)

    def age_s(self, command_seq: int, seq: int) -> float | None:
        """A command's age at tick ``seq``: from the tick of the frame it was computed from.
        None for a command from a frame not rendered yet (``command_seq > seq``)."""
        if command_seq > seq:
            return None
        return (seq - command_seq) * self.dt

    def is_stale(self, age_s: float) -> bool:
        return age_s > self.stale_command_s

    def hold(self, command: np.ndarray, age_s: float) -> None:
        """Drive with ``command``, already ``age_s`` old, until a newer one or it goes stale."""
        self._latest = (self._clock() - age_s, np.asarray(command, dtype=np.float64))

    def timeout(self) -> float:
        """Seconds until the next tick (0: due now)."""
        return max(0.0, self._next - self._clock())

    def tick(self) -> tuple[np.ndarray, bool] | None:
        """None before the next tick is due; then the command to apply for it and whether it
        is fresh (the zero command when not)."""
        now = self._clock()
        if now < self._next:
            return None
        self._next += self.dt
        fresh = self._latest is not None and now - self._latest[0] <= self.stale_command_s
        if fresh and self._latest is not None:
            return self._latest[1], True
        return self._zero.copy(), False
