"""The bounds of servoing, and the controller's session that enforces them: a robot that does
not get closer, wanders off or diverges is stopped with the reason; a command never steps;
paused means one zero twist and then nothing; converged means the image and the command."""

from __future__ import annotations

import numpy as np
import pytest

from tests.closed_loop import drive
from vservo.deploy.catalogue import load_scenario
from vservo.shared.control.law import ConvergenceMonitor
from vservo.shared.control.safety import (
    AccelerationLimit,
    ErrorGrowth,
    ProgressChecker,
    TravelBound,
)

WIDE_ANGLE = [-0.25, 0.0, 0.0, 0.0, 0.0]


def test_the_progress_checker_fails_an_error_that_stops_falling() -> None:
    check = ProgressChecker(fraction=0.1, window_s=10.0, floor_px=1.0)
    t, e = 0.0, 100.0
    for _ in range(100):  # falling 2 % a second: 10 % every 5 s, never 10 s without
        assert check.update(t, e) is None
        t, e = t + 1.0, e * 0.98
    stuck = [check.update(t + dt, e) for dt in np.arange(0.0, 12.0, 1.0)]
    reason = next(r for r in stuck if r is not None)
    assert reason.startswith("no progress: the feature error has not fallen 10% in 1")
    assert "run.progress_window_s = 10" in reason
    backing_off = ProgressChecker(fraction=0.1, window_s=10.0, floor_px=1.0)
    errors = [20.0 + 20 * k for k in range(8)] + [160.0 - 15 * k for k in range(10)]
    # up for 8 s (a unicycle backing off), then down: progress counts from the peak
    assert all(backing_off.update(float(t), e) is None for t, e in enumerate(errors))
    flat = [backing_off.update(18.0 + 0.5 * k, 25.0 + (k % 2)) for k in range(30)]
    assert any(r is not None for r in flat)  # a stall after it is still found
    check.reset()
    assert check.update(0.0, 0.8) is None and check.update(50.0, 0.9) is None  # at the goal


def test_travel_and_growth_bounds_count_from_the_start() -> None:
    travel = TravelBound(factor=4.0)
    assert travel.update(0.25, 1.0) is None  # before the start is known: counted, not judged
    travel.start(0.2)
    travel.start(5.0)  # the first start counts
    assert all(travel.update(0.25, 0.1) is None for _ in range(20))  # 0.25 + 0.5 m
    reason = travel.update(0.25, 0.4)
    assert reason is not None and "travelled 0.85 m from a start 0.20 m" in reason
    assert "at most 0.80 m" in reason
    near = TravelBound(factor=4.0)
    near.start(0.0)  # a start at the goal may still need room: at least 0.1 m
    assert near.update(0.35, 1.0) is None and near.update(0.1, 1.0) is not None
    growth = ErrorGrowth(factor=3.0)
    assert growth.update(100.0, 640) is None and growth.update(299.0, 640) is None
    assert "grew to 301.0 px from 100.0 px" in (growth.update(301.0, 640) or "")
    small = ErrorGrowth(factor=3.0)  # a small first error: a tenth of the width counts
    assert small.update(5.0, 640) is None and small.update(190.0, 640) is None
    assert small.update(193.0, 640) is not None


def test_a_command_never_steps_but_keeps_its_direction_and_a_stop_is_at_once() -> None:
    limit = AccelerationLimit((1.0, 1.0, 2.0))
    want = np.array([0.25, -0.1, 0.6])
    out = limit(want, 0.1)  # from rest: 0.1 m/s and 0.2 rad/s a tick; ωy binds (3×)
    np.testing.assert_allclose(out, want / 3)
    assert np.all(np.abs(out) <= np.array([0.1, 0.1, 0.2]) + 1e-12)
    np.testing.assert_allclose(limit(want, 0.1), 2 * want / 3)  # the same direction
    np.testing.assert_allclose(limit(want, 0.1), want)
    limit.reset()
    np.testing.assert_allclose(limit(np.zeros(3), 0.1), 0.0)
    with pytest.raises(ValueError, match="3 components"):
        limit(np.zeros(2), 0.1)


def test_converged_needs_a_small_error_and_a_small_command_for_frames_in_a_row() -> None:
    monitor = ConvergenceMonitor(0.5, 3, twist_fraction=0.02)
    assert not any(monitor.update(0.3, 0.05) for _ in range(10))  # still commanding
    assert [monitor.update(0.3, 0.01) for _ in range(3)] == [False, False, True]
    assert not monitor.update(None)  # a lost frame starts again


def test_the_session_holds_still_while_paused_and_resumes_on_request() -> None:
    """Paused: one zero command, then none; resumed: commands from rest, never stepping;
    paused again while moving: a zero command at once."""
    sc = load_scenario("paper-exp1").with_overrides(run={"start": "paused"})
    sent = {}

    def requests(k: int, session: object) -> None:
        if k == 3:
            assert session.request("resume", "test") is None  # type: ignore[attr-defined]
        if k == 8:
            sent["pause"] = session.request("pause", "test")  # type: ignore[attr-defined]

    loop = drive(sc, 12, on_frame=requests)
    servo = [d.servo for d in loop.decisions]
    assert servo == ["paused"] * 3 + ["running"] * 5 + ["paused"] * 4
    commands = loop.commands
    np.testing.assert_array_equal(commands[0], np.zeros(3))
    assert commands[1] is None and commands[2] is None and commands[8:] == [None] * 4
    np.testing.assert_array_equal(sent["pause"], np.zeros(3))  # the moving robot stops now
    moving = np.array([c for c in commands[3:8] if c is not None])
    steps = np.abs(np.diff(np.vstack([np.zeros(3), moving]), axis=0))
    assert np.all(steps <= np.array([0.1, 0.1, 0.2]) + 1e-9), steps  # 1 m/s², 2 rad/s² × 0.1 s
    assert loop.decisions[0].reason == "started paused: resume to servo"
    assert loop.last.reason == "paused (test)"
    np.testing.assert_array_equal(loop.poses[0], loop.poses[3])  # it did not move while paused


@pytest.mark.slow
def test_a_wide_angle_lens_left_uncorrected_makes_the_unicycle_wander_and_it_is_stopped() -> None:
    """The first real robot's failure: a k1 = −0.25 lens nobody told vservo about, on a
    differential base. The law's pose from the homography is wrong, and the robot drives off;
    the travel bound stops it, with the reason, and then it holds still. With the lens in
    its calibration the same run converges as the pinhole one does."""
    base = load_scenario("unicycle-exp1")
    pinhole = drive(base, 300)
    corrected = drive(base.with_overrides(camera={"distortion": WIDE_ANGLE}), 300)
    wild = drive(base.with_overrides(perturbations={"distortion": WIDE_ANGLE}), 300)
    for run in (pinhole, corrected):
        assert run.last.output.converged and run.last.servo == "running"
        assert np.abs(run.poses[-1][:2]).max() < 0.005 and abs(run.poses[-1][2]) < 0.005
    assert abs(len(corrected.decisions) - len(pinhole.decisions)) <= 10
    assert wild.last.servo == "stopped" and wild.last.reason.startswith("wandering")
    assert not wild.last.output.converged
    stops = [d.command for d in wild.decisions if d.servo == "stopped"]
    assert stops[0] is not None and not np.any(stops[0]) and stops[1:] == [None]  # one zero
    assert np.linalg.norm(wild.poses[-1][:2]) > 0.2  # it had gone the wrong way
