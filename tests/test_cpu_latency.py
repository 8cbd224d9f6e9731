"""The CPU wake-up latency request: written as the kernel reads it, refused with a reason, held
by the kernel while the supervisor lives and dropped when it stops or is killed."""

from __future__ import annotations

import os
import struct
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO, free_port
from vservo.deploy.cpu_latency import PM_QOS_FILE, CpuLatencyRequest, effective_latency_us
from vservo.deploy.supervisor import Supervisor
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


def test_the_supervisor_holds_the_stacks_request_while_it_runs(tmp_path: Path) -> None:
    baseline = _kernel_baseline()
    sup = Supervisor(
        "paper-exp1", robot="qos", endpoint=f"tcp/127.0.0.1:{free_port()}", log=lambda line: None
    )
    assert sup.stack.cpu_latency_us == 0  # the shipped stack's choice
    sup.open()
    try:
        assert sup.cpu_latency.held and effective_latency_us() == 0
    finally:
        sup.shutdown()
    assert effective_latency_us() == baseline and not sup.cpu_latency.held


def test_a_supervisor_that_cannot_hold_the_request_runs_and_says_why(tmp_path: Path) -> None:
    said: list[str] = []
    sup = Supervisor(
        "paper-exp1", robot="noqos", endpoint=f"tcp/127.0.0.1:{free_port()}", log=said.append
    )
    sup.cpu_latency = CpuLatencyRequest(0, tmp_path / "absent")  # as where the file is missing
    sup.open()
    try:
        assert not sup.cpu_latency.held
        assert [line for line in said if "CPU wake-up latency not held" in line], said
        assert str(tmp_path / "absent") in said[0]
    finally:
        sup.shutdown()
