"""The tick policy on a fake clock: lockstep re-sends, real-time ticks, stale commands."""

from __future__ import annotations

import numpy as np

from vservo.shared.sim.ticking import Lockstep, RealTime


class FakeClock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_lockstep_resends_a_frame_only_when_it_waited_resend_s() -> None:
    clock = FakeClock()
    lock = Lockstep(resend_s=0.5, clock=clock)
    assert not lock.resend_due() and lock.timeout() == 0.5
    clock.now += 0.3
    assert not lock.resend_due() and abs(lock.timeout() - 0.2) < 1e-12
    clock.now += 0.2
    assert lock.resend_due() and lock.timeout() == 0.0
    lock.sent_again()
    assert not lock.resend_due() and abs(lock.waiting_s() - 0.5) < 1e-12
    clock.now += 1.0
    lock.sent_new()
    assert lock.waiting_s() == 0.0


def test_real_time_ticks_at_the_rate_with_the_latest_fresh_command() -> None:
    clock = FakeClock()
    rt = RealTime(dt=0.1, stale_command_s=0.5, zero=np.zeros(3), clock=clock)
    assert rt.tick() is None and abs(rt.timeout() - 0.1) < 1e-12
    clock.now += 0.1
    tick = rt.tick()
    assert tick is not None and not tick[1] and not tick[0].any()  # nothing to drive with yet
    rt.hold(np.array([0.1, 0.0, 0.2]), age_s=0.0)
    clock.now += 0.1
    tick = rt.tick()
    assert tick is not None and tick[1] and np.array_equal(tick[0], [0.1, 0.0, 0.2])
    assert rt.tick() is None  # one tick per period, however often asked


def test_a_stale_command_leaves_the_robot_still() -> None:
    clock = FakeClock()
    rt = RealTime(dt=0.1, stale_command_s=0.5, zero=np.zeros(3), clock=clock)
    rt.hold(np.ones(3), age_s=0.2)  # computed from a frame two ticks old
    for _ in range(3):  # 0.1 … 0.3 s later: 0.3 … 0.5 s old, still fresh
        clock.now += 0.1
        assert (tick := rt.tick()) is not None and tick[1]
    clock.now += 0.1  # 0.6 s old
    tick = rt.tick()
    assert tick is not None and not tick[1] and not tick[0].any()


def test_command_age_counts_from_its_frame_and_a_future_frame_is_refused() -> None:
    rt = RealTime(dt=0.1, stale_command_s=0.5, zero=np.zeros(2), clock=FakeClock())
    assert rt.age_s(command_seq=10, seq=10) == 0.0
    age = rt.age_s(command_seq=4, seq=10)
    assert age is not None and abs(age - 0.6) < 1e-12 and rt.is_stale(age)
    assert rt.age_s(command_seq=11, seq=10) is None
