"""The CPU wake-up latency request: written as the kernel reads it, refused with a reason, held
by the kernel while the supervisor lives and dropped when it stops or is killed."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import REPO, free_port
from vservo.deploy.catalogue import load_stack
from vservo.deploy.cpu_latency import PM_QOS_FILE, CpuLatencyRequest, effective_latency_us
from vservo.deploy.status import query_status
from vservo.deploy.supervisor import Supervisor
from vservo.shared.config import ConfigError, StackConfig
from vservo.shared.config.stack import NO_CPU_LATENCY_REQUEST

LATENCY_US = 7  # a value nothing else asks for, so the kernel's answer shows our request


def _kernel_baseline() -> int:
    """The effective latency before the test's request; skips where the kernel's file cannot
    be read and written (not Linux, or not root), or where something else already asks
    for LATENCY_US or less, which would hide ours."""
    baseline = effective_latency_us()
    if baseline is None or not os.access(PM_QOS_FILE, os.W_OK):
        pytest.skip(f"{PM_QOS_FILE} cannot be read and written here (needs Linux and root)")
    if baseline <= LATENCY_US:
        pytest.skip(f"another process holds a CPU latency request of {baseline} µs")
    return baseline


def test_a_request_is_written_as_the_kernel_reads_it(tmp_path: Path) -> None:
    qos = tmp_path / "qos"
    qos.touch()
    request = CpuLatencyRequest(LATENCY_US, qos)
    assert request.hold() and request.held and request.status == f"held at {LATENCY_US} µs"
    assert request.hold()  # holding twice keeps the one request
    assert qos.read_bytes() == struct.pack("=i", LATENCY_US)
    assert effective_latency_us(qos) == LATENCY_US
    request.release()
    request.release()
    assert not request.held and "released" in request.status


def test_no_request_and_a_refused_one_say_why(tmp_path: Path) -> None:
    none = CpuLatencyRequest(NO_CPU_LATENCY_REQUEST, tmp_path / "absent")
    assert not none.hold() and none.status == "not requested"
    assert not (tmp_path / "absent").exists()
    missing = CpuLatencyRequest(0, tmp_path / "absent")
    assert not missing.hold() and not missing.held
    assert str(tmp_path / "absent") in missing.status and "No such file" in missing.status
    not_a_device = CpuLatencyRequest(0, tmp_path)  # a directory cannot be opened to write
    assert not not_a_device.hold() and "Is a directory" in not_a_device.status
    missing.release()  # nothing held: nothing to do
    assert effective_latency_us(tmp_path / "absent") is None
    (tmp_path / "short").write_bytes(b"\x00\x00")
    assert effective_latency_us(tmp_path / "short") is None


@pytest.mark.alone
def test_the_kernel_drops_the_request_of_a_killed_process() -> None:
    baseline = _kernel_baseline()
    request = CpuLatencyRequest(LATENCY_US)
    assert request.hold(), request.status
    try:
        assert effective_latency_us() == LATENCY_US
    finally:
        request.release()
    assert effective_latency_us() == baseline
    holder = subprocess.Popen(
        [
            sys.executable,
            "-c",
            "import sys; from deploy.cpu_latency import CpuLatencyRequest as R; "
            f"r = R({LATENCY_US}); assert r.hold(), r.status; print('held', flush=True); "
            "sys.stdin.read()",
        ],
        cwd=REPO,
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        assert holder.stdout is not None and holder.stdout.readline() == "held\n"
        assert effective_latency_us() == LATENCY_US
    finally:
        holder.kill()
        holder.wait(timeout=10)
    assert effective_latency_us() == baseline  # SIGKILL closed its file: no request is left


def _controller_only(**fields: object) -> StackConfig:
    """The lightest stack that runs episodes: the controller alone (it waits for features)."""
    return StackConfig(stages=(("controller",),), **fields)  # type: ignore[arg-type]


@pytest.mark.slow
@pytest.mark.alone
def test_the_supervisor_holds_the_request_only_while_it_runs_in_real_time() -> None:
    baseline = _kernel_baseline()
    assert load_stack().cpu_latency_us == 0  # the shipped stack's choice…
    assert load_stack().cpu_latency_modes == ("realtime",)  # …for real-time runs only
    sup = Supervisor(
        "paper-exp1",
        robot="qos",
        endpoint=f"tcp/127.0.0.1:{free_port()}",
        stack=_controller_only(),
        overrides=['run.mode="realtime"'],
        log=lambda line: None,
    )
    sup.open()
    try:
        assert not sup.cpu_latency.held  # an open stack runs nothing yet
        sup.start()
        assert sup.cpu_latency.held and effective_latency_us() == 0
        assert status_of(sup)["cpu_latency"] == "held at 0 µs"
        sup.idle()
        assert not sup.cpu_latency.held and effective_latency_us() == baseline
        sup.begin_episode("paper-exp1", ['run.mode="lockstep"'])
        sup.start()  # a lockstep run paces itself: no request
        assert not sup.cpu_latency.held and effective_latency_us() == baseline
        assert status_of(sup)["mode"] == "lockstep"
        assert "not requested in lockstep" in status_of(sup)["cpu_latency"]
        sup.idle()
        sup.begin_episode("paper-exp1", ['run.mode="realtime"'])
        sup.start()
        assert sup.cpu_latency.held and effective_latency_us() == 0
    finally:
        sup.shutdown()
    assert effective_latency_us() == baseline and not sup.cpu_latency.held


@pytest.mark.slow
@pytest.mark.alone
def test_a_stack_file_that_lists_lockstep_holds_it_there_too(tmp_path: Path) -> None:
    baseline = _kernel_baseline()
    path = tmp_path / "stack.toml"
    path.write_text(
        'stages = [["controller"]]\ncpu_latency_us = 5\ncpu_latency_modes = ["lockstep"]\n'
    )
    sup = Supervisor(
        "paper-exp1",
        robot="qoslock",
        endpoint=f"tcp/127.0.0.1:{free_port()}",
        stack=load_stack(path),
        log=lambda line: None,
    )
    try:
        sup.start()
        assert sup.cpu_latency.held and effective_latency_us() == 5
    finally:
        sup.shutdown()
    assert effective_latency_us() == baseline


def test_an_unknown_run_mode_in_the_stack_file_is_refused(tmp_path: Path) -> None:
    path = tmp_path / "stack.toml"
    path.write_text('stages = [["controller"]]\ncpu_latency_modes = ["real-time"]\n')
    with pytest.raises(ConfigError, match=r"cpu_latency_modes\[0\]: 'real-time' is not one of"):
        load_stack(path)


@pytest.mark.slow
def test_a_supervisor_that_cannot_hold_the_request_runs_and_says_why(tmp_path: Path) -> None:
    said: list[str] = []
    sup = Supervisor(
        "paper-exp1",
        robot="noqos",
        endpoint=f"tcp/127.0.0.1:{free_port()}",
        stack=_controller_only(),
        overrides=['run.mode="realtime"'],
        log=said.append,
    )
    sup.cpu_latency = CpuLatencyRequest(0, tmp_path / "absent")  # as where the file is missing
    try:
        sup.start()
        assert not sup.cpu_latency.held
        assert [line for line in said if "CPU wake-up latency not held" in line], said
        assert str(tmp_path / "absent") in said[0]
        assert str(tmp_path / "absent") in status_of(sup)["cpu_latency"]
    finally:
        sup.shutdown()


def status_of(sup: Supervisor) -> dict[str, Any]:
    """The supervisor's status as ``vservo status`` receives it, over the bus."""
    answer = query_status(sup.robot, sup.endpoint)
    assert answer is not None
    return answer
