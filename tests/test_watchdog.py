"""The supervisor's watchdog on a loop that is stuck while its heartbeat still runs (the
SIGSTOP case, where the heartbeat stops too, is in tests/test_faults.py), and what it says of
a service that does not start in time."""

from __future__ import annotations

import sys

import pytest

from tests.conftest import REPO
from vservo.deploy.supervisor import Supervisor, SupervisorError
from vservo.shared.config import ServiceConfig, StackConfig


@pytest.mark.slow
def test_a_service_whose_loop_is_stuck_is_killed_and_restarted(endpoint: str, robot: str) -> None:
    policy = ServiceConfig(watchdog_s=2.0, max_restarts=1, backoff_s=0.1, backoff_max_s=0.1)
    stack = StackConfig(stages=(("controller",),), services={"controller": policy})
    lines: list[str] = []
    sup = Supervisor("paper-exp1", robot=robot, endpoint=endpoint, stack=stack, log=lines.append)
    child = sup.children["controller"]
    child.argv = [
        sys.executable,
        str(REPO / "tests" / "hung_loop.py"),
        "controller",
        *child.argv[3:],
    ]
    try:
        sup.start()
        # Hung twice (max_restarts 1): the supervisor gives up and says why.
        sup.wait()
        assert sup.failure is not None, "\n".join(lines)
        assert "loop made no progress" in sup.failure, sup.failure
        row = sup.table()[0]
        assert row["restarts"] == 1 and row["state"] == "failed"
        assert row["reason"].startswith("hung: its loop made no progress"), row
        assert any("is hung: its loop made no progress" in x for x in lines), "\n".join(lines)
        assert any("ready; now the loop blocks for good" in x for x in lines)
    finally:
        sup.shutdown()
    assert child.proc is not None and child.proc.poll() is not None


def test_a_service_not_ready_in_time_is_named_with_what_it_was_doing(
    endpoint: str, robot: str
) -> None:
    """The camera renders the reference image before it is ready: with a ready timeout far
    shorter than that, the error names it, says it runs and how much CPU it used, and quotes
    the last line it logged."""
    policy = ServiceConfig(ready_timeout_s=0.2)
    stack = StackConfig(stages=(("camera",),), services={"camera": policy})
    sup = Supervisor("paper-exp1", robot=robot, endpoint=endpoint, stack=stack, log=lambda _: None)
    with pytest.raises(SupervisorError) as err:
        sup.start()
    text = str(err.value)
    assert "camera not ready within 0.2 s" in text, text
    assert "camera (pid " in text and "starting, running, " in text and "s of CPU" in text
    assert "last said" in text, text
    child = sup.children["camera"]
    assert child.proc is not None and child.proc.poll() is not None  # stopped on the way out
