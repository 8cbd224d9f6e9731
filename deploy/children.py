"""A supervised service's record (``Child``), its states (``ChildState``), and what the
supervisor's monitor does with it next (``decide``): a pure function of the record, the
service's policy (``ServiceConfig``: restart, backoff, watchdog), the time and how its
process stands, so the restart and watchdog rules are tested without a process.

States: ``starting`` (spawned, no liveliness token yet), ``ready`` (token seen),
``restarting`` (died; respawned after a backoff), ``exited`` (ended and its policy does not
restart it), ``failed`` (refused its configuration, or kept failing: the stack fails),
``stopped`` (stopped by the supervisor, for good)."""

from __future__ import annotations

import subprocess
import threading
from dataclasses import dataclass, field
from enum import Enum, StrEnum
from typing import Any

from vservo.deploy.processes import exit_text
from vservo.shared.config.stack import ServiceConfig
from vservo.shared.runtime import EXIT_CONFIG

DRAIN_S = 1.0  # how long an exited child's last lines may take to be forwarded


class ChildState(StrEnum):
    STARTING = "starting"
    READY = "ready"
    RESTARTING = "restarting"
    EXITED = "exited"
    FAILED = "failed"
    STOPPED = "stopped"


# The states the monitor leaves alone: nothing runs and nothing will, unless asked.
SETTLED = frozenset({ChildState.EXITED, ChildState.FAILED, ChildState.STOPPED})


@dataclass
class Child:
    """One supervised service: its command line, process, state and restart bookkeeping
    (times are ``time.monotonic()`` seconds)."""

    name: str
    argv: list[str]
    proc: subprocess.Popen[str] | None = None
    state: ChildState = ChildState.STARTING
    restarts: int = 0
    exit_code: int | None = None
    restart_at: float | None = None
    status: dict[str, Any] = field(default_factory=dict)
    last_line: str = ""  # the last line it logged: what it was doing
    error_line: str = ""  # the last error it logged
    forwarder: threading.Thread | None = None  # copies its output to the log, until EOF
    drain_until: float | None = None  # after its exit: how long to wait for its last lines
    last_beat: float | None = None  # its last status (or becoming ready)
    loop_age_s: float = 0.0  # from its last status
    hung: str | None = None  # why the watchdog killed the current process
    reason: str | None = None  # why it was last restarted
    ready_at: float | None = None  # its liveliness token was last seen

    @property
    def pid(self) -> int | None:
        return self.proc.pid if self.proc else None


class Act(Enum):
    WAIT = "wait"  # nothing to do now
    RESPAWN = "respawn"  # its backoff is over: start its process again
    KILL = "kill"  # hung (``why``): SIGKILL it; its exit is then handled as a death
    DRAIN = "drain"  # exited, its last lines still coming: look again (until ``at``)
    EXIT = "exit"  # exited (``why``) and its policy does not restart it
    FAIL = "fail"  # the stack fails (``why``: the failure)
    RESTART = "restart"  # died (``why``): respawn at ``at``


@dataclass(frozen=True)
class Decision:
    act: Act
    why: str = ""
    at: float | None = None


def decide(
    child: Child, policy: ServiceConfig, now: float, code: int | None, output_open: bool
) -> Decision:
    """What the monitor does next with ``child`` at ``now``, its process ended with ``code``
    (None: still running) and its output still open (``output_open``) or not.

    A running, ready child is hung when no status came for ``policy.watchdog_s`` (the process
    is stopped or frozen) or its loop has not come back for input that long (a deadlock, a
    blocking call). An ended one whose configuration was refused (``EXIT_CONFIG``) fails the
    stack at once — a restart would be refused again; otherwise ``policy.restart`` (always,
    on-failure, never) decides, up to ``policy.max_restarts``, each after a backoff
    ``backoff_s·2^restarts`` capped at ``backoff_max_s``."""
    if child.restart_at is not None:
        return Decision(Act.RESPAWN) if now >= child.restart_at else Decision(Act.WAIT)
    if child.proc is None or child.state in SETTLED:
        return Decision(Act.WAIT)
    if code is None:
        return _hung(child, policy, now)
    if output_open:
        until = child.drain_until or now + DRAIN_S
        if now < until:
            return Decision(Act.DRAIN, at=until)
    how = f"hung: {child.hung}; killed" if child.hung else exit_text(code)
    if code == EXIT_CONFIG and not child.hung:
        said = child.error_line.partition(": ")[2] or how
        return Decision(Act.FAIL, f"{child.name} refused the configuration: {said}")
    if not (policy.restart == "always" or (policy.restart == "on-failure" and code != 0)):
        return Decision(Act.EXIT, how)
    if child.restarts >= policy.max_restarts:
        return Decision(
            Act.FAIL,
            f"{child.name} keeps failing ({how}; "
            f"{child.restarts} restarts, limit {policy.max_restarts})",
        )
    delay = min(policy.backoff_max_s, policy.backoff_s * 2**child.restarts)
    return Decision(Act.RESTART, how, at=now + delay)


def _hung(child: Child, policy: ServiceConfig, now: float) -> Decision:
    limit = policy.watchdog_s
    if not limit or child.state != ChildState.READY or child.hung or child.last_beat is None:
        return Decision(Act.WAIT)
    silent = now - child.last_beat
    if silent > limit:
        return Decision(Act.KILL, f"no heartbeat for {silent:.1f} s (stopped or frozen)")
    if child.loop_age_s > limit:
        return Decision(Act.KILL, f"its loop made no progress for {child.loop_age_s:.1f} s")
    return Decision(Act.WAIT)
