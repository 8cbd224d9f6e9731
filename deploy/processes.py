"""Child processes as the supervisor, the viewer and the campaign's trial servers end them:
SIGTERM (or another way to ask), a grace period, then SIGKILL; how a process ended or how
busy it is, as words; and a free loopback port for a stack of its own."""

from __future__ import annotations

import os
import random
import signal
import socket
import subprocess
import time
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

STOP_TIMEOUT_S = 10.0  # how long a process asked to end may take before it is killed


def terminate(
    procs: Sequence[subprocess.Popen[Any]],
    timeout_s: float = STOP_TIMEOUT_S,
    *,
    ask: Callable[[subprocess.Popen[Any]], None] | None = None,
    on_kill: Callable[[int], None] | None = None,
) -> None:
    """End ``procs``: each is asked (``ask``, default SIGTERM) in the order given, all share
    one grace period of ``timeout_s``, and one still running after it is SIGKILLed
    (``on_kill(i)`` told first, with its index). Returns once every one has exited."""
    for proc in procs:
        if proc.poll() is None:
            (ask or (lambda p: p.send_signal(signal.SIGTERM)))(proc)
    deadline = time.monotonic() + timeout_s
    for i, proc in enumerate(procs):
        try:
            proc.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            if on_kill is not None:
                on_kill(i)
            proc.kill()
            proc.wait()


def exit_text(code: int) -> str:
    """A process's end as ``Popen.returncode`` tells it: ``exit code 1``, ``signal SIGKILL``."""
    return f"exit code {code}" if code >= 0 else f"signal {signal.Signals(-code).name}"


def cpu_seconds(pid: int) -> float:
    """User + system CPU time of a process so far (``/proc/<pid>/stat``); NaN if unknown."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")
    except (OSError, IndexError, ValueError):
        return float("nan")


def _ephemeral_ports() -> tuple[int, int]:
    """The kernel's range for the local ports of outgoing connections."""
    try:
        lo, hi = Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split()
        return int(lo), int(hi)
    except (OSError, ValueError):
        return 32768, 60999


def free_port() -> int:
    """A loopback TCP port free now, outside the ephemeral range: a port the kernel hands
    out (bind to port 0) can be taken by any outgoing connection before it is listened on,
    and a stack's ten sessions make many."""
    lo, hi = _ephemeral_ports()
    start, stop = (20000, lo) if lo > 21000 else (hi + 1, 65536)
    pick = random.SystemRandom()
    for _ in range(100):
        port = pick.randrange(start, stop)
        with socket.socket() as s:
            try:
                s.bind(("127.0.0.1", port))
            except OSError:
                continue
            return port
    with socket.socket() as s:  # every try taken: whatever the kernel gives
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def free_endpoint() -> str:
    """A loopback endpoint on a port free now: each benchmark run gets its own network."""
    return f"tcp/127.0.0.1:{free_port()}"
