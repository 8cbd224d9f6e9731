"""Child processes as the supervisor, the viewer and the campaign's trial servers end them:
SIGTERM (or another way to ask), a grace period, then SIGKILL; and how a process ended or
how busy it is, as words."""

from __future__ import annotations

import os
import signal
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
