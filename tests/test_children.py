"""The supervisor's restart and watchdog rules (``deploy.children.decide``) and a service's
episode switch (``shared.runtime.EpisodeSwitch``), without a process: records, policies and
times given by hand."""

from __future__ import annotations

import dataclasses
import subprocess
import threading

import pytest

from vservo.deploy.children import DRAIN_S, Act, Child, ChildState, Decision, decide
from vservo.shared.config.stack import ServiceConfig
from vservo.shared.messages import Episode
from vservo.shared.runtime import EXIT_CONFIG, EpisodeSwitch

POLICY = ServiceConfig(
    restart="on-failure", max_restarts=3, backoff_s=0.5, backoff_max_s=1.5, watchdog_s=5.0
)
NOW = 1000.0


def _child(**fields: object) -> Child:
    """A record with a process object that is never run (``decide`` only asks whether there
    is one)."""
    proc = subprocess.Popen.__new__(subprocess.Popen)
    return dataclasses.replace(Child("features", [], proc=proc), **fields)  # type: ignore[arg-type]


def test_a_ready_child_is_hung_when_its_heartbeat_or_its_loop_stops() -> None:
    beating = _child(state=ChildState.READY, last_beat=NOW - 1.0, loop_age_s=0.2)
    assert decide(beating, POLICY, NOW, None, True) == Decision(Act.WAIT)
    silent = dataclasses.replace(beating, last_beat=NOW - 5.5)
    assert decide(silent, POLICY, NOW, None, True) == Decision(
        Act.KILL, "no heartbeat for 5.5 s (stopped or frozen)"
    )
    stuck = dataclasses.replace(beating, loop_age_s=6.0)
    assert decide(stuck, POLICY, NOW, None, True) == Decision(
        Act.KILL, "its loop made no progress for 6.0 s"
    )
    # Not yet ready, already being killed, or no watchdog: never hung.
    for child, policy in [
        (dataclasses.replace(stuck, state=ChildState.STARTING), POLICY),
        (dataclasses.replace(stuck, hung="before"), POLICY),
        (stuck, dataclasses.replace(POLICY, watchdog_s=0.0)),
    ]:
        assert decide(child, policy, NOW, None, True).act == Act.WAIT


def test_a_death_is_restarted_with_a_doubling_backoff_up_to_its_limit() -> None:
    child = _child(state=ChildState.READY)
    delays = []
    for restarts in range(3):
        d = decide(dataclasses.replace(child, restarts=restarts), POLICY, NOW, -9, False)
        assert d.act == Act.RESTART and d.why == "signal SIGKILL" and d.at is not None
        delays.append(d.at - NOW)
    assert delays == [0.5, 1.0, 1.5]  # 0.5·2^k, capped at backoff_max_s
    failed = decide(dataclasses.replace(child, restarts=3), POLICY, NOW, 1, False)
    assert failed == Decision(Act.FAIL, "features keeps failing (exit code 1; 3 restarts, limit 3)")
    hung = decide(dataclasses.replace(child, hung="no heartbeat"), POLICY, NOW, -9, False)
    assert hung.act == Act.RESTART and hung.why == "hung: no heartbeat; killed"


def test_the_policy_says_which_exits_are_restarted() -> None:
    child = _child(state=ChildState.READY)
    assert decide(child, POLICY, NOW, 0, False) == Decision(Act.EXIT, "exit code 0")
    always = dataclasses.replace(POLICY, restart="always")
    assert decide(child, always, NOW, 0, False).act == Act.RESTART
    never = dataclasses.replace(POLICY, restart="never")
    assert decide(child, never, NOW, 1, False) == Decision(Act.EXIT, "exit code 1")


def test_a_refused_configuration_fails_the_stack_at_once() -> None:
    child = _child(state=ChildState.STARTING, error_line="ERROR vservo.features: bad gain")
    assert decide(child, POLICY, NOW, EXIT_CONFIG, False) == Decision(
        Act.FAIL, "features refused the configuration: bad gain"
    )
    # A hung process killed by the watchdog is a death, whatever its code.
    hung = dataclasses.replace(child, hung="stuck")
    assert decide(hung, POLICY, NOW, EXIT_CONFIG, False).act == Act.RESTART


def test_an_exit_waits_for_its_last_lines_a_while_and_a_backoff_for_its_time() -> None:
    child = _child(state=ChildState.READY)
    assert decide(child, POLICY, NOW, 1, True) == Decision(Act.DRAIN, at=NOW + DRAIN_S)
    draining = dataclasses.replace(child, drain_until=NOW + 0.3)
    assert decide(draining, POLICY, NOW, 1, True) == Decision(Act.DRAIN, at=NOW + 0.3)
    assert decide(draining, POLICY, NOW + 0.4, 1, True).act == Act.RESTART  # waited enough
    waiting = _child(state=ChildState.RESTARTING, restart_at=NOW + 0.2)
    assert decide(waiting, POLICY, NOW, None, False) == Decision(Act.WAIT)
    assert decide(waiting, POLICY, NOW + 0.2, None, False) == Decision(Act.RESPAWN)


@pytest.mark.parametrize("state", [ChildState.EXITED, ChildState.FAILED, ChildState.STOPPED])
def test_a_settled_child_is_left_alone(state: ChildState) -> None:
    assert decide(_child(state=state), POLICY, NOW, 1, False) == Decision(Act.WAIT)


def _episode(seq: int, line: str) -> Episode:
    return Episode(seq=seq, stamp=0.0, args={"features": line})


def test_the_episode_switch_runs_the_newest_episode_and_idles_on_an_idle_one() -> None:
    switch = EpisodeSwitch("features", current=1)
    assert not switch.heard(Episode(seq=2, stamp=0.0, args={"camera": "x"}))  # not ours
    assert not switch.heard(_episode(1, "--scenario a"))  # the one it runs
    assert switch.heard(_episode(3, "--scenario c"))
    assert not switch.heard(_episode(2, "--scenario b"))  # older than the one announced
    begun: list[int] = []
    assert switch.take(begin=lambda: begun.append(switch.current)) == (3, "--scenario c")
    assert switch.current == 3 and begun == [3] and not switch.pending
    assert switch.heard(_episode(3, ""))  # idle: end this episode's loop
    assert not switch.pending
    assert not switch.heard(_episode(2, ""))  # an older idle announcement: nothing


def test_the_switch_gives_nothing_once_the_process_shuts_down() -> None:
    switch = EpisodeSwitch("features", current=0)
    got: list[object] = []
    waiter = threading.Thread(target=lambda: got.append(switch.take(begin=lambda: None)))
    waiter.start()
    switch.shut_down()
    waiter.join(timeout=10)
    assert not waiter.is_alive() and got == [None]
