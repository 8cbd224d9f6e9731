"""``vservo run``: one servoing run of a scenario from start to summary.

The runner starts the supervisor in-process, watches the servo error, matches and states on
the bus, shows progress, stops at convergence or at the iteration limit, waits for the
recorder to catch up, stops the stack and returns the summary.
"""

from __future__ import annotations

import math
import shutil
import statistics
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import cv2
import numpy as np

from vservo.deploy.catalogue import load_scenario
from vservo.deploy.results import PreflightSummary, RunSummary
from vservo.deploy.supervisor import Supervisor, SupervisorError, recording_args
from vservo.shared.bus import DEFAULT_ENDPOINT
from vservo.shared.geometry.camera import intrinsic_matrix, project, target_corners, target_in_view
from vservo.shared.geometry.homography import transfer
from vservo.shared.geometry.kinematics import (
    camera_position,
    ground_to_camera,
    path_length,
    pose_error,
)
from vservo.shared.messages import Command, Matches, PreflightReport, ServoError, State
from vservo.shared.runtime import parse_overrides
from vservo.shared.sim.urdf import limit_margin


@dataclass
class RunOptions:
    """What ``vservo run`` was asked for."""

    scenario: str = "paper-exp1"
    max_iterations: int | None = None
    realtime: bool = False
    record: str | None = None
    runs_dir: str = "runs"
    robot: str = "robot0"
    endpoint: str = DEFAULT_ENDPOINT
    overrides: list[str] = field(default_factory=list)
    profile: str | None = None
    quiet_services: bool = False
    # Every service's log line (and the supervisor's) is also appended to this file.
    service_log: str | None = None
    view: bool = False
    # Called with each new frame's number and the supervisor, on the runner's thread (fault
    # injection in deploy/bench/faults.py); it must return quickly.
    on_frame: Callable[[int, Supervisor], None] | None = None
    # `vservo check`: the pre-flight check at once, then the run ends (no servoing).
    check: bool = False


EXIT_STOPPED = 4  # the exit code: servoing stopped at a bound, or the pre-flight check failed


class RunFailed(RuntimeError):
    """The stack could not run (not: the run did not converge)."""


def _median(values: list[float]) -> float:
    return float(statistics.median(values)) if values else math.nan


@dataclass
class RunResult:
    """``summary`` the summary JSON's fields (see the README); ``mode`` lockstep or realtime;
    ``iterations_per_s`` over the servo loop (None for one iteration)."""

    summary: RunSummary
    mode: str
    iterations_per_s: float | None
    mismatches: int = 0  # kept inliers off the true homography (see ``count_mismatches``)
    max_velocity: tuple[float, ...] = ()  # largest |component| commanded, per component
    preflight: PreflightReport | None = None  # the pre-flight check's report, if one ran
    cpu_latency: str = ""  # the CPU wake-up latency request while it ran (deploy.cpu_latency)


def run(
    opts: RunOptions, out: TextIO = sys.stdout, supervisor: Supervisor | None = None
) -> RunResult:
    """Run a scenario to convergence or its iteration limit: on a stack of its own, started
    and stopped here, or as the next episode of ``supervisor``'s started stack (its robot and
    endpoint, not those of ``opts``), which is left serving, its services idle. A served stack
    that fails on the way is stopped (``RunFailed``)."""
    log_file = open(opts.service_log, "a", encoding="utf-8") if opts.service_log else None
    log_lock = threading.Lock()
    tty = out.isatty()

    def log(line: str) -> None:
        if log_file is not None:
            with log_lock:
                log_file.write(f"{time.strftime('%H:%M:%S')} {line}\n")
                log_file.flush()
        if opts.quiet_services and not line.startswith("[supervisor]"):
            return
        out.write(("\n" if tty else "") + line + "\n")
        out.flush()

    try:
        return _run(opts, out, log, supervisor)
    finally:
        if log_file is not None:
            with log_lock:
                log_file.close()
                log_file = None


def _run(
    opts: RunOptions, out: TextIO, log: Callable[[str], None], served: Supervisor | None
) -> RunResult:
    overrides = list(opts.overrides)
    if opts.max_iterations is not None:
        overrides.append(f"run.max_iterations={opts.max_iterations}")
    if opts.realtime:
        overrides.append('run.mode="realtime"')
    # `vservo run` is the user's "servo now"; `vservo check` probes the axes, then holds.
    overrides.append('run.start="check"' if opts.check else 'run.start="running"')
    scenario = load_scenario(opts.scenario).with_overrides(**parse_overrides(overrides))
    stamp = time.strftime("%Y%m%d-%H%M%S")
    recording = (
        Path(opts.record) if opts.record else Path(opts.runs_dir) / f"{scenario.name}-{stamp}.rrd"
    )
    if recording.exists():
        raise RunFailed(f"{recording} exists already: choose another --record path")
    recording.parent.mkdir(parents=True, exist_ok=True)
    state_file = recording.with_suffix(".sim-state")
    state_file.unlink(missing_ok=True)
    started = time.monotonic()
    try:
        stack = _open_stack(opts, overrides, recording, out, log, served)
        seen = _observe(stack, opts, scenario, out, deadline=started + scenario.run.timeout_s)
    finally:
        state_file.unlink(missing_ok=True)
    return _summarise(seen, stack, scenario, recording, started)


@dataclass
class _Stack:
    """A started stack and the runner's subscriptions to it (made before any service
    started: no frame is missed)."""

    supervisor: Supervisor
    served: bool  # an episode of a stack that serves on after the run
    mark: Any  # the bus's state before this run (a served stack's bus keeps nothing of it)
    errors: Any
    matches: Any
    states: Any
    commands: Any
    reports: Any
    cpu_latency: str = ""  # the request's status once the stack started


def _open_stack(
    opts: RunOptions,
    overrides: list[str],
    recording: Path,
    out: TextIO,
    log: Callable[[str], None],
    served: Supervisor | None,
) -> _Stack:
    """Start the run's stack (or the next episode of ``served``), recording into
    ``recording``, with the runner subscribed to what it watches."""
    service_args = recording_args(recording)
    if opts.view:
        from vservo.deploy.view import start_live_viewer

        _, viewer_url, where = start_live_viewer()
        service_args["recorder"] += ["--viewer", viewer_url]
        out.write(where + "\n")
    if served is None:
        supervisor = Supervisor(
            opts.scenario,
            robot=opts.robot,
            endpoint=opts.endpoint,
            overrides=overrides,
            service_args=service_args,
            profile=opts.profile,
            log=log,
        )
    else:
        supervisor, supervisor.log = served, log
    bus = supervisor.bus
    try:
        supervisor.open()
        if served is not None:
            supervisor.begin_episode(opts.scenario, overrides, service_args)
        keys = bus.keys
        stack = _Stack(
            supervisor,
            served is not None,
            bus.mark(),
            bus.subscribe({keys.servo_error: ServoError}, depth=4096),
            bus.subscribe({keys.matches: Matches}, depth=4096),
            bus.subscribe({keys.state: State}, depth=4096),
            bus.subscribe({keys.command: Command}, depth=4096),
            bus.subscribe({keys.preflight: PreflightReport}, depth=16),
        )
        supervisor.start()
        stack.cpu_latency = supervisor.cpu_latency.status
    except SupervisorError as exc:
        supervisor.shutdown()
        raise RunFailed(str(exc)) from None
    except BaseException:
        supervisor.shutdown()
        raise
    return stack


@dataclass
class _Seen:
    """What the runner saw of a run, frames 0…``last.seq``."""

    last: ServoError
    converged: bool
    stopped: str | None
    report: PreflightReport | None
    lost_frames: int
    peak: list[float]  # the largest |component| commanded, per component
    loop_s: float  # from the first frame's servo error to the last's
    poses: dict[int, Any]
    joints: dict[int, np.ndarray]  # an arm's
    matches: list[Matches]
    stage: dict[str, list[float]]  # ms per frame, by stage


def _observe(stack: _Stack, opts: RunOptions, scenario: Any, out: TextIO, deadline: float) -> _Seen:
    """Watch the run to its end — converged, stopped by a bound, the iteration limit, the
    pre-flight check's report (``vservo check``) — showing progress; then hold the robot,
    wait for the last frame's matches and for the recorder. A stack that fails, stalls or
    outlives ``run.timeout_s`` raises ``RunFailed``; it is stopped unless it is a served
    stack that ran to the end, which serves on, its services idle. ``deadline``: the
    monotonic time ``run.timeout_s`` after the run began."""
    supervisor, tty = stack.supervisor, out.isatty()
    poses: dict[int, Any] = {}
    joints: dict[int, np.ndarray] = {}
    kept_matches: list[Matches] = []
    stage: dict[str, list[float]] = defaultdict(list)
    last: ServoError | None = None
    converged = False
    stopped: str | None = None
    report: PreflightReport | None = None
    lost_frames = 0
    peak: list[float] = []
    loop_started: float | None = None
    progressed = time.monotonic()
    max_it = scenario.run.max_iterations
    ok = False
    try:
        while True:
            if supervisor.failure:
                raise RunFailed(supervisor.failure)
            if time.monotonic() > deadline:
                raise RunFailed(f"no result within run.timeout_s = {scenario.run.timeout_s} s")
            if time.monotonic() - progressed > scenario.run.stall_timeout_s:
                raise RunFailed(
                    f"the loop stalled: no new frame for {scenario.run.stall_timeout_s:.0f} s "
                    f"after frame {last.seq if last else 'none'}; services:\n"
                    + _table_text(supervisor.table())
                )
            err = stack.errors.get(timeout=0.5)
            _keep(stack.states, poses, joints)
            kept_matches += stack.matches.drain()
            report = next(iter(stack.reports.drain()[-1:]), report)
            if opts.check and report is not None:
                break
            if err is None:
                continue
            if last is not None and err.seq <= last.seq:
                continue  # a re-sent frame after a restart: already counted
            if loop_started is None:
                loop_started = time.monotonic()
            progressed = time.monotonic()
            last = err
            lost_frames += err.status == "lost"
            if opts.on_frame is not None:
                opts.on_frame(err.seq, supervisor)
            stage["control"].append(err.control_ms)
            for cmd in stack.commands.drain():
                vals = np.abs(np.asarray(cmd.values, dtype=np.float64))
                peak = list(np.maximum(peak, vals)) if peak else list(vals)
            if tty:
                out.write(
                    f"\r  iteration {err.seq + 1:5d}   feature error {err.mean_px:8.2f} px"
                    f"   inliers {err.n_features:5d}   {err.status:4s} "
                )
                out.flush()
            if err.converged:
                converged = True
                break
            if err.servo == "stopped":
                stopped = err.reason
                break
            if err.seq + 1 >= max_it:
                break
        loop_s = time.monotonic() - loop_started if loop_started else math.nan
        # Hold the robot: without the simulator no new frame starts, so the recording ends
        # where the run did (a frame already on its way may still arrive). A ROS 2 robot:
        # the bridge sends its zero twist as it stops, then the simulated one stops.
        for robot in ("simulator", "ros2", "ros2_robot"):
            if robot in supervisor.stack.order:
                if stack.served:
                    supervisor.idle([robot])
                else:
                    supervisor.retire(robot)
        # The last frame's matches left before its servo error, but the hub delivers each
        # subscription on a thread of its own: they may come just after it.
        if last is None:  # `vservo check` on a robot that gave no frame: nothing to wait for
            raise RunFailed("the stack gave no frame")
        if report is None and (opts.check or scenario.run.preflight):  # on its own thread
            report = next(iter(_until_seq(stack.reports, last.seq, LAST_MATCHES_S)[-1:]), None)
        kept_matches += _until_seq(stack.matches, last.seq, LAST_MATCHES_S)
        supervisor.wait_for_recorder(last.seq)
        if stack.served:
            supervisor.idle()  # every loop ended: the recording is closed
        ok = True
    except SupervisorError as exc:
        raise RunFailed(str(exc)) from None
    finally:
        if not stack.served or not ok:
            supervisor.shutdown()
        else:
            supervisor.bus.release(stack.mark)
    if tty:
        out.write("\n")
    _keep(stack.states, poses, joints)
    # The run is frames 0…last.seq: a state or matches of a frame after it (the simulator's
    # step on the last command, before it was stopped) may or may not have arrived, so they
    # count in nothing — the summary of a lockstep run is the same every time.
    return _Seen(
        last=last,
        converged=converged,
        stopped=stopped,
        report=report,
        lost_frames=lost_frames,
        peak=peak,
        loop_s=loop_s,
        poses={k: v for k, v in poses.items() if k <= last.seq},
        joints={k: v for k, v in joints.items() if k <= last.seq},
        matches=[m for m in kept_matches if m.seq <= last.seq],
        stage=stage,
    )


def _summarise(
    seen: _Seen, stack: _Stack, scenario: Any, recording: Path, started: float
) -> RunResult:
    """The run's summary and the bench's extras from what the runner saw."""
    supervisor = stack.supervisor
    last, poses = seen.last, seen.poses
    final_pose = poses.get(last.seq)
    iterations = last.seq + 1
    path = np.array([poses[k] for k in sorted(poses)], dtype=np.float64)
    stage = defaultdict(list, {k: list(v) for k, v in seen.stage.items()})
    for m in seen.matches:
        for name, ms in m.timings_ms.items():
            stage[name].append(ms)
    # The share of each frame's matches that the estimator kept (the median frame's, the
    # least): what it had to reject.
    ratios = [float(m.inlier.mean()) for m in seen.matches if len(m.inlier)]
    known = len(path) > 0  # a real robot's pose is not known
    summary = RunSummary(
        scenario=scenario.name,
        converged=seen.converged,
        stopped=seen.stopped,
        iterations=iterations,
        final_feature_error_px=last.mean_px if last.status == "ok" else None,
        final_pose_error=pose_error(final_pose) if final_pose is not None else None,
        lost_frames=seen.lost_frames,
        path_length_m=path_length(path) if known else None,
        straight_line_m=float(np.linalg.norm(camera_position(path[:1]))) if known else None,
        min_target_in_view=min(
            (target_in_view(p, scenario.target, scenario.camera) for p in path), default=None
        ),
        inlier_ratio=float(statistics.median(ratios)) if ratios else None,
        inlier_ratio_min=min(ratios) if ratios else None,
        # An arm: how close any joint came to its limits, on any frame (rad).
        joint_limit_margin_rad=(
            limit_margin(np.array(list(seen.joints.values()))) if seen.joints else None
        ),
        recording=str(recording),
        detector=scenario.features.detector,
        estimator=scenario.features.estimator,
        restarts=supervisor.restarts(),
        stage_ms={name: _median(v) for name, v in sorted(stage.items())},
        wall_s=time.monotonic() - started,
        preflight=None if seen.report is None else PreflightSummary.of(seen.report),
    )
    rate = (iterations - 1) / seen.loop_s if iterations > 1 and seen.loop_s > 0 else None
    mismatches = sum(count_mismatches(m, poses.get(m.seq), scenario) for m in seen.matches)
    return RunResult(
        summary,
        scenario.run.mode,
        rate,
        mismatches,
        tuple(seen.peak),
        seen.report,
        stack.cpu_latency,
    )


LAST_MATCHES_S = 5.0  # how long a run's end waits for its last frame's matches
MISMATCH_PX = 5.0  # a kept inlier this far from where the true homography puts it


def count_mismatches(m: Matches, pose: Any, scenario: Any) -> int:
    """Inliers of ``m`` that disagree with the ground truth: the true homography of the target
    plane from the desired view to the view at the simulator's ``pose`` (x, z, θ) maps the
    desired point more than ``MISMATCH_PX`` from its match."""
    if pose is None or not len(m.inlier) or not m.inlier.any():
        return 0
    K = intrinsic_matrix(scenario.camera)
    corners = target_corners(scenario.target)
    desired = project(corners, K).astype(np.float32)
    current = project(ground_to_camera(corners, np.asarray(pose, dtype=np.float64)), K)
    H = cv2.getPerspectiveTransform(desired, current.astype(np.float32))
    des = m.desired_xy[m.inlier].astype(np.float64)
    err = np.linalg.norm(transfer(H, des) - m.current_xy[m.inlier], axis=1)
    return int(np.count_nonzero(err > MISMATCH_PX))


def _table_text(rows: list[dict[str, Any]]) -> str:
    return "\n".join(
        f"  {r['name']:<11} pid {r['pid']}  {r['state']:<10} restarts {r['restarts']}  "
        f"seq {r['seq']}  {r['counters']}"
        for r in rows
    )


def _vservo_command() -> str:
    """How to type ``vservo`` here: the bare name where it is on the PATH, else the script
    beside this interpreter (``.venv/bin/vservo`` after ``make run``)."""
    beside = Path(sys.executable).parent / "vservo"
    found = shutil.which("vservo")
    if found is not None and Path(found).resolve() == beside.resolve():
        return "vservo"
    try:
        return str(beside.relative_to(Path.cwd()))
    except ValueError:
        return str(beside)


def _until_seq(inbox: Any, seq: int, timeout: float) -> list[Any]:
    """What ``inbox`` holds now, and what comes until a message of frame ``seq`` (or later)
    is among it, ``timeout`` seconds at most."""
    got = inbox.drain()
    end = time.monotonic() + timeout
    while not any(m.seq >= seq for m in got) and (left := end - time.monotonic()) > 0:
        if (m := inbox.get(timeout=left)) is None:
            break
        got.append(m)
    return got


def _keep(states: Any, poses: dict[int, Any], joints: dict[int, np.ndarray]) -> None:
    """The states received so far: each frame's true pose and an arm's joint positions."""
    for st in states.drain():
        poses[st.seq] = st.pose
        if st.joints is not None:
            joints[st.seq] = st.joints


def format_summary(result: RunResult) -> str:
    """The one-screen summary printed after a run."""
    s = result.summary
    fe = s.final_feature_error_px
    if s.converged:
        verdict = "yes"
    elif s.stopped:
        verdict = f"NO: servoing stopped at frame {s.iterations - 1}: {s.stopped}"
    else:
        verdict = "NO"
    if s.path_length_m is None or s.straight_line_m is None:
        path = "path          unknown (a real robot: vservo does not know its pose)"
    else:
        in_view = "–" if s.min_target_in_view is None else f"{s.min_target_in_view:.0%}"
        path = (
            f"path          {s.path_length_m:.2f} m for a start {s.straight_line_m:.2f} m away;"
            f" target in view ≥ {in_view}"
        )
    joints = (
        ""
        if s.joint_limit_margin_rad is None
        else f"; joints ≥ {s.joint_limit_margin_rad:.2f} rad inside their limits"
    )
    rate = f"   ({result.iterations_per_s:.1f} iterations/s)" if result.iterations_per_s else ""
    pose = "unknown (a real robot)" if s.final_pose_error is None else s.final_pose_error.text()
    lines = [
        f"scenario      {s.scenario} ({result.mode}, {s.detector} + {s.estimator})",
        f"converged     {verdict}" + ("" if s.stopped else f" after {s.iterations} iterations"),
        f"feature error {fe:.3f} px" if fe is not None else "feature error (target lost)",
        f"pose error    {pose}",
        f"{path}; {s.lost_frames} frame(s) lost{joints}",
        "stages (median ms)  " + "  ".join(f"{k} {v:.1f}" for k, v in s.stage_ms.items()),
        f"wall time     {s.wall_s:.1f} s{rate}",
        "restarts      " + (", ".join(f"{k} {v}" for k, v in s.restarts.items() if v) or "none"),
        f"CPU wake-up   {result.cpu_latency or 'not requested'}",
        f"recording     {s.recording}",
        f"view it with  {_vservo_command()} view {s.recording}",
        "              (add --web where there is no display: it prints the URL to open)",
    ]
    return "\n".join(lines)


def format_check(report: PreflightReport) -> str:
    """The pre-flight check's table: each axis's verdict and what was measured."""
    verdict = "passed" if report.passed else "FAILED"
    lines = [f"pre-flight check {verdict}" + (f": {report.failure}" if report.failure else "")]
    width = max((len(a) for a in report.details), default=0)
    lines += [f"  {axis:<{width}}  {text}" for axis, text in report.details.items()]
    return "\n".join(lines)
