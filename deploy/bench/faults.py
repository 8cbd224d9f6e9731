"""``vservo bench faults``: SIGKILL one service in the middle of a run — or SIGSTOP it, so
that it hangs — and watch the robot.

Each case is a ``vservo run`` of a scenario (lockstep or real time) during which the named
service is killed (``kill``) or stopped (``hang``: the process stays, its heartbeat and loop
stop, so only the supervisor's watchdog can tell) once the loop has reached ``kill_frame``.
The supervisor restarts it; this module watches the simulator's states on the bus, stamped on
arrival with this process's monotonic clock, and measures:

- ``downtime_s``: from the kill until the restarted service has declared its liveliness token;
- ``zero_velocity_after_s`` (real time): from the kill until the first state whose applied
  twist is exactly zero — the simulator's stale-command timeout at work (for a killed
  simulator: until its successor publishes, from rest where the state file left it);
- ``moved_while_down_m``: how far the robot went between the kill and the service being back
  (real time: the commands already on their way, then nothing once the stale timeout has
  stopped it); ``ticks_while_down`` likewise in simulator ticks. Lockstep time only advances
  with commands, so a lockstep robot holds still by construction (at most the one tick
  already in flight at the kill). ``held_still``: in real time every tick from
  ``stale_command_s`` after the newest frame that can have been in the pipeline at the kill
  until the service was back is at rest (if the service is back sooner, the robot only ever
  ran on commands younger than the timeout); in lockstep at most that one tick advanced.

The recorder is not in the control loop: killing it must not disturb the run at all; the
recording continues in ``<name>.part1.rrd`` (``shared.recording.read_run`` joins the parts).
"""

from __future__ import annotations

import argparse
import io
import math
import os
import signal
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from vservo.deploy.bench.common import fmt, machine_info
from vservo.deploy.catalogue import load_scenario
from vservo.deploy.interrupt import keep_on_interrupt
from vservo.deploy.output import write_json
from vservo.deploy.processes import free_endpoint
from vservo.deploy.results import RunRow
from vservo.deploy.runner import RunOptions, run
from vservo.deploy.supervisor import Supervisor
from vservo.shared.keys import SERVICES
from vservo.shared.messages import State
from vservo.shared.runtime import parse_overrides

IN_LOOP = ("camera", "features", "controller", "simulator")  # the recorder only listens
FAULTS = ("kill", "hang")


@dataclass
class _Watch:
    """Kills ``service`` at ``kill_frame`` and keeps every state seen afterwards."""

    service: str
    kill_frame: int
    stale_s: float = 0.5  # the scenario's run.stale_command_s
    fault: str = "kill"  # kill: SIGKILL; hang: SIGSTOP (the watchdog must find it)
    dt_s: float = 0.1  # its tick in real time, 1 / run.rate_hz
    killed_at: float | None = None
    killed_pid: int | None = None
    kill_seq: int | None = None
    ready_at: float | None = None
    reason: str | None = None  # the supervisor's reason for the restart
    states: list[tuple[float, State]] = field(default_factory=list)
    _thread: threading.Thread | None = None
    _inbox: Any = None
    _sup: Supervisor | None = None

    def on_frame(self, seq: int, sup: Supervisor) -> None:
        if self._thread is None:
            inbox = sup.bus.subscribe({sup.bus.keys.state: State}, depth=4096)
            self._inbox, self._sup = inbox, sup
            self._thread = threading.Thread(
                target=self._collect, args=(inbox, sup), daemon=True, name="fault-watch"
            )
            self._thread.start()
        if self.killed_at is None and seq >= self.kill_frame:
            pid = sup.children[self.service].pid
            if pid is None:
                return
            self.kill_seq = seq
            self.killed_pid = pid
            self.killed_at = time.monotonic()
            os.kill(pid, signal.SIGSTOP if self.fault == "hang" else signal.SIGKILL)

    def _collect(self, inbox: Any, sup: Supervisor) -> None:
        for st in inbox:
            self.states.append((time.monotonic(), st))

    def close(self) -> None:
        """Stop watching; ``ready_at``: when the supervisor saw the successor's token, on the
        same clock as the states. The successor declares it before it handles anything, so a
        state moved by its first command always comes later. (Polling the table instead
        once counted such a state as "while down".)"""
        if self._inbox is not None:
            self._inbox.close()
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        if self.killed_at is not None and self._sup is not None:
            back, reason = self._sup.last_return(self.service)
            if back is not None and back > self.killed_at:
                self.ready_at, self.reason = back, reason


def _path_length(poses: list[np.ndarray]) -> float:
    """Distance travelled in the ground plane (m) along consecutive poses (x, z, θ)."""
    if len(poses) < 2:
        return 0.0
    xy = np.array([p[:2] for p in poses])
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


def measure(w: _Watch, mode: str) -> dict[str, Any]:
    """The numbers of one case from what the watch saw (see the module docstring); the
    hold-still numbers only for services in the loop."""
    out: dict[str, Any] = {
        "killed": w.killed_at is not None,
        "downtime_s": None,
        "zero_velocity_after_s": None,
        "moved_while_down_m": None,
        "ticks_while_down": None,
        "held_still": None,
    }
    if w.killed_at is None:
        return out
    t_kill = w.killed_at
    t_back = w.ready_at if w.ready_at is not None else float("inf")
    if w.ready_at is not None:
        out["downtime_s"] = w.ready_at - t_kill
    after = [(t, s) for t, s in w.states if t > t_kill]
    down = [(t, s) for t, s in after if t <= t_back]
    seq_at_kill = max((s.seq for t, s in w.states if t <= t_kill), default=None)
    if down and seq_at_kill is not None:
        out["ticks_while_down"] = max(s.seq for _, s in down) - seq_at_kill
    if w.service not in IN_LOOP:
        return out
    if w.service == "simulator":
        # The robot's own process was down: nothing moved it until its successor published,
        # and that one starts from rest (zero twist) where the state file left it.
        # The first state at rest after the kill is the successor's (one already on its way
        # from the killed process may arrive just after the kill).
        zero = next(((t, s) for t, s in after if not np.any(s.twist)), None)
        if zero is not None and seq_at_kill is not None:
            out["zero_velocity_after_s"] = zero[0] - t_kill if mode == "realtime" else None
            in_flight = [s for t, s in after if t < zero[0]]
            out["held_still"] = all(s.seq <= seq_at_kill + 1 for s in in_flight)
        return out
    before = [s for t, s in w.states if t <= t_kill]
    poses = ([before[-1].pose] if before else []) + [s.pose for _, s in down]
    out["moved_while_down_m"] = _path_length(poses)
    if mode == "realtime":
        # At rest from the start of the last run of zero-twist states before the service was
        # back: commands already on their way at the kill may still move the robot (a stale
        # tick can come between them), then the stale timeout stops it for good.
        rest = len(down)
        while rest > 0 and not np.any(down[rest - 1][1].twist):
            rest -= 1
        if rest < len(down):
            out["zero_velocity_after_s"] = down[rest][0] - t_kill
        # Counted in ticks, not on this process's clock: the newest command can come from a
        # frame two ticks after the kill (already in the pipeline); it may drive the robot
        # for stale_command_s, then every tick while the service is down must be at rest.
        horizon = (seq_at_kill or 0) + 3 + math.ceil(w.stale_s / w.dt_s)
        late = [s for _, s in down if s.seq >= horizon]
        out["held_still"] = w.ready_at is not None and all(not np.any(s.twist) for s in late)
    else:
        # At most the tick already in flight when the kill came.
        out["held_still"] = (out["ticks_while_down"] or 0) <= 1
    return out


@dataclass(frozen=True, kw_only=True)
class FaultRow(RunRow):
    """One case: which service was killed or hung in which mode, at which frame, the run's row
    with its restarts per service, and ``measure``'s numbers (see the module docstring)."""

    service: str
    mode: str
    fault: str
    kill_frame: int | None
    restart_reason: str | None
    restarts: dict[str, int]
    recording: str
    killed: bool
    downtime_s: float | None
    zero_velocity_after_s: float | None
    moved_while_down_m: float | None
    ticks_while_down: int | None
    held_still: bool | None


def run_with_kill(
    service: str,
    mode: str,
    *,
    folder: Path,
    kill_frame: int = 15,
    scenario: str = "paper-exp1",
    endpoint: str | None = None,
    robot: str | None = None,
    overrides: list[str] | None = None,
    fault: str = "kill",
) -> FaultRow:
    """One case: a run of ``scenario`` in ``mode`` with ``service`` SIGKILLed (``fault``
    kill) or SIGSTOPped (hang) at ``kill_frame``."""
    if fault not in FAULTS:
        raise ValueError(f"fault must be one of {', '.join(FAULTS)}, got {fault!r}")
    if service not in SERVICES:
        raise ValueError(f"unknown service {service!r} (known: {', '.join(SERVICES)})")
    if mode not in ("lockstep", "realtime"):
        raise ValueError(f"mode must be lockstep or realtime, got {mode!r}")
    folder.mkdir(parents=True, exist_ok=True)
    record = folder / f"{service}-{mode}-{fault}.rrd"
    for old in folder.glob(f"{service}-{mode}-{fault}*.rrd"):
        old.unlink()
    sc = load_scenario(scenario).with_overrides(**parse_overrides(overrides or []))
    watch = _Watch(service, kill_frame, sc.run.stale_command_s, fault, 1.0 / sc.run.rate_hz)
    opts = RunOptions(
        scenario=scenario,
        realtime=mode == "realtime",
        record=str(record),
        robot=robot or f"fault{service}{mode}",
        endpoint=endpoint or free_endpoint(),
        overrides=list(overrides or []),
        quiet_services=True,
        on_frame=watch.on_frame,
    )
    try:
        result = run(opts, out=io.StringIO())
    finally:
        watch.close()
    return FaultRow(
        service=service,
        mode=mode,
        fault=fault,
        kill_frame=watch.kill_seq,
        restart_reason=watch.reason,
        restarts=result.summary.restarts,
        recording=str(record),
        **RunRow.outcome(result.summary, result.mismatches),
        **measure(watch, mode),
    )


def cmd_faults(args: argparse.Namespace) -> int:
    services = args.services.split(",") if args.services else list(SERVICES)
    modes = args.modes.split(",")
    faults = args.faults.split(",")
    rows: list[FaultRow] = []
    print(
        f"{'service':<11}{'mode':<10}{'fault':<6}{'conv.':>6}{'iter.':>6}{'restarts':>9}"
        f"{'down s':>8}{'zero-v s':>10}{'ticks':>7}{'moved mm':>10}"
    )
    cases = [(s, m, f) for s in services for m in modes for f in faults]
    partial = keep_on_interrupt(args.json, lambda: {"benchmark": "faults", "rows": rows})
    with partial:
        _run_cases(cases, args, rows)
    write_json(args.json, {"benchmark": "faults", "machine": machine_info(), "rows": rows})
    return 0 if all(r.converged for r in rows) else 1


def _run_cases(
    cases: list[tuple[str, str, str]], args: argparse.Namespace, rows: list[FaultRow]
) -> None:
    for service, mode, fault in cases:
        r = run_with_kill(
            service,
            mode,
            folder=Path(args.out),
            kill_frame=args.kill_frame,
            scenario=args.scenario,
            overrides=args.set,
            fault=fault,
        )
        rows.append(r)
        moved = None if r.moved_while_down_m is None else 1e3 * r.moved_while_down_m
        print(
            f"{service:<11}{mode:<10}{fault:<6}{'yes' if r.converged else 'NO':>6}"
            f"{r.iterations:>6}{r.restarts[service]:>9}"
            f"{fmt(r.downtime_s, '.2f'):>8}{fmt(r.zero_velocity_after_s, '.2f'):>10}"
            f"{fmt(r.ticks_while_down, 'd'):>7}{fmt(moved, '.1f'):>10}",
            flush=True,
        )


def add_parser(bsub: Any) -> None:
    p = bsub.add_parser(
        "faults", help="SIGKILL or SIGSTOP each service mid-run: restart, hold, converge"
    )
    p.add_argument("--services", default=None, help=f"comma list of {', '.join(SERVICES)}")
    p.add_argument("--modes", default="lockstep,realtime")
    p.add_argument("--faults", default="kill", help="comma list of kill (SIGKILL), hang (SIGSTOP)")
    p.add_argument("--kill-frame", type=int, default=15)
    p.add_argument("--scenario", default="paper-exp1")
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="scenario overrides for every run",
    )
    p.add_argument("--out", default="runs/faults", help="folder for the recordings")
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_faults)
