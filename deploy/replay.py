"""``vservo replay RUN.rrd…``: the recorded camera frames (and states) go back on Zenoh in
place of the simulator and the camera while the supervisor runs today's features and
controller services; with ``--check`` the recomputed commands and errors are compared with
the recorded ones (``shared.recording.compare``: signals, tolerances, the first deviating
frame).

Several recordings (files, or folders searched for ``*.rrd``) are a suite: each is checked by
a ``vservo replay`` of its own on its own loopback network, up to ``--jobs`` at once, and one
table and one JSON document (``SuiteResult``) report them all.

A check replays in lockstep: every frame of a lockstep run; of a real-time run, the frames
its pipeline processed, with their stamps (``RecordedRun.replay_frames``). It refuses, with
the reason, a recording of another layout (``RecordedRun.format_error``) and one whose images
are not the pixels the features service consumed (``RecordedRun.inexact_images``): either
would be a false pass or a false failure. ``--set`` replays the recorded images through
changed settings: open loop (the recorded states, new features and commands), the deviation
is the result of the what-if, not a failure.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

from vservo.deploy.catalogue import REPLAY_STACK, load_stack
from vservo.deploy.output import write_json
from vservo.deploy.processes import free_endpoint, terminate
from vservo.deploy.supervisor import Supervisor, SupervisorError
from vservo.shared.bus import DEFAULT_ENDPOINT, Inbox
from vservo.shared.config import ASSET_DIR, ConfigError, Ros2Config, scenario_from_toml, to_toml
from vservo.shared.messages import Command, ServoError
from vservo.shared.recording import COMMAND_NAMES, RecordedRun, RecordingError, read_run
from vservo.shared.recording import entities as E
from vservo.shared.recording.compare import (
    TOLERANCES,
    Deviation,
    SignalCheck,
    check_signals,
    first_deviation,
    parse_tolerances,
)
from vservo.shared.recording.writer import vservo_version
from vservo.shared.runtime import parse_overrides

STALL_S = 60.0  # no new command for this long: the replay failed
TRAILING_S = 2.0  # real time: how long the last frames may trail the replay's end
WAKE_S = 0.5  # at most this long between two looks at the stack while messages wait
EXIT_PASS, EXIT_DEVIATION, EXIT_REFUSED, EXIT_STACK = 0, 1, 2, 3
Outcome = Literal["pass", "fail", "what-if", "refused", "error"]
EXIT_OF: dict[str, int] = {
    "pass": EXIT_PASS,
    "what-if": EXIT_PASS,
    "fail": EXIT_DEVIATION,
    "refused": EXIT_REFUSED,
    "error": EXIT_STACK,
}


@dataclass(frozen=True)
class CheckResult:
    """One recording replayed (the JSON schema of docs/regression.md). ``mode``: how it was
    recorded; ``replayed``: how it was replayed; ``frames``: frames sent; ``recomputed``:
    frames that got a command; ``missing``: frames that got none (lockstep: a deviation);
    ``first_deviation``: where it first left the recording (None: nowhere); ``signals``: each
    checked signal; ``what_if``: the ``--set`` overrides (then a deviation is the result);
    ``result``: pass, fail, what-if, refused (the recording cannot be checked, ``reason``
    says why) or error (the stack failed, ``reason``); ``elapsed_s``: wall time."""

    recording: str
    result: Outcome
    reason: str | None = None
    mode: str | None = None
    replayed: str | None = None
    frames: int = 0
    recomputed: int = 0
    missing: list[int] = dataclasses.field(default_factory=list)
    first_deviation: Deviation | None = None
    signals: dict[str, SignalCheck] = dataclasses.field(default_factory=dict)
    tolerances: dict[str, float] = dataclasses.field(default_factory=dict)
    what_if: list[str] = dataclasses.field(default_factory=list)
    elapsed_s: float = 0.0

    @property
    def exit_code(self) -> int:
        return EXIT_OF[self.result]

    @classmethod
    def from_json(cls, data: dict[str, Any]) -> CheckResult:
        first = data.get("first_deviation")
        return cls(
            **{
                **data,
                "first_deviation": Deviation(**first) if first else None,
                "signals": {k: SignalCheck(**v) for k, v in data.get("signals", {}).items()},
            }
        )

    def failure_text(self) -> str:
        """One line: why it did not pass (empty if it did)."""
        if self.result in ("pass", "what-if"):
            return ""
        if self.reason:
            return self.reason
        d = self.first_deviation
        if d is None:
            return "failed"
        s = self.signals.get(d.signal)
        if s is None:
            return f"frame {d.frame}: {d.signal} (of {len(self.missing)} frames without one)"
        return (
            f"frame {d.frame}: {d.signal} out of tolerance {s.tolerance:g} "
            f"(largest |Δ| {s.max_abs_deviation:.3g} at frame {s.at_frame})"
        )


@dataclass(frozen=True)
class SuiteResult:
    """Every recording of a ``--check`` (``vservo replay --json``): ``vservo`` the version that
    checked, ``recordings`` one ``CheckResult`` each, the counts, and ``all_passed``."""

    vservo: str
    recordings: list[CheckResult]
    passed: int
    failed: int
    refused: int
    errors: int
    all_passed: bool
    elapsed_s: float

    @classmethod
    def of(cls, results: list[CheckResult], elapsed_s: float) -> SuiteResult:
        count = {k: sum(r.result == k for r in results) for k in EXIT_OF}
        return cls(
            vservo=vservo_version(),
            recordings=results,
            passed=count["pass"] + count["what-if"],
            failed=count["fail"],
            refused=count["refused"],
            errors=count["error"],
            all_passed=all(r.exit_code == EXIT_PASS for r in results),
            elapsed_s=elapsed_s,
        )

    @property
    def exit_code(self) -> int:
        return max((r.exit_code for r in self.recordings), default=EXIT_REFUSED)


def recordings_in(paths: list[str]) -> list[Path]:
    """The recordings ``paths`` name: files as given, folders searched for ``*.rrd`` (the
    later segments of a run, ``<name>.partN.rrd``, go with their first; hidden folders, such
    as a campaign's ``.running/`` of runs not finished, are not searched); ``ValueError`` for
    a path that does not exist or a folder without one."""
    found: list[Path] = []
    for item in paths:
        p = Path(item)
        if p.is_dir():
            files = sorted(
                f
                for f in p.rglob("*.rrd")
                if ".part" not in f.stem
                and not any(d.startswith(".") for d in f.relative_to(p).parts[:-1])
            )
            if not files:
                raise ValueError(f"{p}: no .rrd recording in this folder")
            found += files
        elif p.exists():
            found.append(p)
        else:
            raise ValueError(f"{p}: no such file or folder")
    return list(dict.fromkeys(found))


def _scenario_file(
    run: RecordedRun, mode: Literal["lockstep", "realtime"], sets: list[str], folder: Path
) -> Path:
    """The recorded scenario, made runnable without the files it named (the reference comes
    from the recording, nothing is rendered: a texture that is not found is replaced by the
    packaged one), with the ``--set`` overrides."""
    sc = scenario_from_toml(run.scenario_toml or "")
    texture = sc.target.texture
    if not (Path(texture).is_file() or (ASSET_DIR / texture).is_file()):
        texture = "astronaut.png"
    sc = dataclasses.replace(
        sc,
        target=dataclasses.replace(sc.target, texture=texture),
        features=dataclasses.replace(sc.features, reference_image=""),
        run=dataclasses.replace(sc.run, mode=mode),
        # the recorded frames come from replay, whatever camera took them, as raw pixels;
        # nothing goes out to a ROS 2 graph
        camera=dataclasses.replace(
            sc.camera, source="sim", intrinsics="auto", device="", encoding="raw"
        ),
        ros2=Ros2Config(),
    )
    if sets:
        sc = sc.with_overrides(**parse_overrides(sets))
    path = folder / "replayed-scenario.toml"
    path.write_text(to_toml(sc), encoding="utf-8")
    return path


def _refusal(run: RecordedRun, check: bool) -> str | None:
    if run.scenario_toml is None or run.reference is None:
        return f"{run.paths[0]}: no scenario or reference image recorded"
    if check:
        return run.format_error() or run.inexact_images()
    return None


def replay_one(
    path: Path,
    *,
    check: bool,
    realtime: bool = False,
    record: str | None = None,
    sets: list[str] | None = None,
    tolerances: dict[str, float] | None = None,
    robot: str = "robot0",
    endpoint: str = DEFAULT_ENDPOINT,
    log: Callable[[str], None] | None = None,
) -> CheckResult:
    """Replay one recording through today's services and compare (``CheckResult``)."""
    sets, tolerances = list(sets or []), dict(tolerances or TOLERANCES)
    say = log or (lambda line: None)
    try:
        run = read_run(path)
    except RecordingError as exc:
        return CheckResult(str(path), "refused", str(exc))
    if (why := _refusal(run, check)) is not None:
        return CheckResult(str(path), "refused", why, mode=run.mode)
    if run.truncated:
        say(f"{', '.join(map(str, run.truncated))} cut short; replaying the frames before the cut")
    mode: Literal["lockstep", "realtime"] = "realtime" if realtime else "lockstep"
    frames = run.replay_frames(mode)
    with tempfile.TemporaryDirectory(prefix="vservo-replay-") as tmp:
        try:
            scenario = _scenario_file(run, mode, sets, Path(tmp))
        except ConfigError as exc:
            return CheckResult(str(path), "refused", f"{path}: {exc}", mode=run.mode)
        stack = load_stack(REPLAY_STACK)
        if not record:
            stages = tuple(tuple(n for n in st if n != "recorder") for st in stack.stages)
            services = {k: v for k, v in stack.services.items() if k != "recorder"}
            stack = dataclasses.replace(
                stack, stages=tuple(st for st in stages if st), services=services
            )
        service_args = {"replay": ["--input", str(path.resolve()), "--mode", mode]}
        if record:
            Path(record).parent.mkdir(parents=True, exist_ok=True)
            service_args["recorder"] = ["--output", str(record)]
        sup = Supervisor(
            str(scenario),
            robot=robot,
            endpoint=endpoint,
            stack=stack,
            service_args=service_args,
            log=log or (lambda line: None),
        )
        started = time.monotonic()
        try:
            computed, done = _collect(sup, mode, frames, bool(record))
        except SupervisorError as exc:
            rows = "; ".join(
                f"{r['name']} {r['state']} (restarts {r['restarts']})" for r in sup.table()
            )
            return CheckResult(
                str(path),
                "error",
                f"{exc} [{rows}]",
                mode=run.mode,
                replayed=mode,
                frames=len(frames),
            )
        finally:
            sup.shutdown()  # also on Ctrl-C: the stack stops before the interrupt goes on
    signals = check_signals(run.series, computed, frames, tolerances)
    missing = [f for f in frames if f not in done] if mode == "lockstep" else []
    first = first_deviation(signals, missing)
    outcome: Outcome = "what-if" if sets else ("pass" if first is None else "fail")
    return CheckResult(
        recording=str(path),
        result=outcome,
        mode=run.mode,
        replayed=mode,
        frames=len(frames),
        recomputed=len(done),
        missing=missing,
        first_deviation=first,
        signals=signals,
        tolerances=tolerances,
        what_if=sets,
        elapsed_s=round(time.monotonic() - started, 3),
    )


def _collect(
    sup: Supervisor, mode: str, frames: list[int], recording: bool
) -> tuple[dict[str, dict[int, float]], set[int]]:
    """Run the stack until every frame (lockstep) or the last one (real time) has its command
    and servo error; the recomputed signals and the frames that got a command."""
    computed: dict[str, dict[int, float]] = {}
    sup.open()
    keys = sup.bus.keys
    inbox: Inbox[Command | ServoError] = sup.bus.subscribe(
        {keys.command: Command, keys.servo_error: ServoError}, depth=4096
    )
    sup.start()
    last_new = time.monotonic()
    done: set[int] = set()  # frames with their command
    errors: set[int] = set()  # frames with their servo error
    trailing_until: float | None = None  # real time: the replay is done; wait so long

    def take(msg: Command | ServoError) -> bool:
        """Record one message; True if a frame got its first command."""
        if isinstance(msg, ServoError):
            computed.setdefault(E.MEAN_PX, {})[msg.seq] = msg.mean_px
            computed.setdefault(E.ERROR_NORM, {})[msg.seq] = msg.error_norm
            errors.add(msg.seq)
            return False
        for n, v in zip(COMMAND_NAMES[msg.model], msg.values, strict=True):
            computed.setdefault(E.command(n), {})[msg.seq] = float(v)
        fresh = msg.seq not in done
        done.add(msg.seq)
        return fresh

    def all_in() -> bool:
        """Lockstep: every frame has its command and its servo error (they travel on two
        keys, and the command, sent express, may overtake the error). Real time (frames are
        skipped): the last frame has both, or the replay is done and ``TRAILING_S`` has
        passed since."""
        wanted = set(frames) if mode == "lockstep" else set(frames[-1:])
        if wanted <= done and wanted <= errors:
            return True
        return trailing_until is not None and time.monotonic() >= trailing_until

    while not all_in():
        msg = inbox.get(timeout=WAKE_S)  # the next message, or a look at the stack
        if msg is not None and take(msg):
            last_new = time.monotonic()
        if sup.failure:
            raise SupervisorError(sup.failure)
        if mode == "realtime" and trailing_until is None:
            row = next((r for r in sup.table() if r["name"] == "replay"), None)
            if row and row.get("counters", {}).get("done"):
                trailing_until = time.monotonic() + TRAILING_S
        if time.monotonic() - last_new > STALL_S:
            raise SupervisorError(
                f"no new command for {STALL_S:.0f} s after frame {max(done, default=-1)}"
            )
    if recording and done & errors:
        sup.wait_for_recorder(max(done & errors))
    return computed, done


def _child(path: Path, args: argparse.Namespace, out: Path, endpoint: str, robot: str) -> list[str]:
    cmd = [sys.executable, "-m", "vservo.deploy.cli", "replay", str(path), "--check"]
    cmd += ["--json", str(out), "--endpoint", endpoint, "--robot", robot]
    for item in args.tolerance:
        cmd += ["--tolerance", item]
    for item in args.set:
        cmd += ["--set", item]
    return cmd


def check_suite(
    files: list[Path], args: argparse.Namespace, progress: Callable[[CheckResult], None]
) -> list[CheckResult]:
    """Check every recording, each by a ``vservo replay`` of its own on its own loopback
    network, ``args.jobs`` at once; the results in the order of ``files``."""
    procs: list[subprocess.Popen[bytes]] = []

    def one(k: int, path: Path, tmp: Path) -> CheckResult:
        out = tmp / f"{k}.json"
        cmd = _child(path, args, out, free_endpoint(), f"check{os.getpid()}x{k}")
        proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT)
        procs.append(proc)
        text = proc.communicate()[0].decode(errors="replace")
        try:
            result = CheckResult.from_json(json.loads(out.read_text())["recordings"][0])
        except (OSError, ValueError, KeyError, IndexError, TypeError):
            tail = " | ".join(text.strip().splitlines()[-3:])
            result = CheckResult(str(path), "error", f"exit {proc.returncode}: {tail}")
        progress(result)
        return result

    with tempfile.TemporaryDirectory(prefix="vservo-suite-") as tmp:
        pool = ThreadPoolExecutor(max_workers=max(1, args.jobs))
        try:
            futures = [pool.submit(one, k, f, Path(tmp)) for k, f in enumerate(files)]
            return [f.result() for f in futures]
        finally:  # Ctrl-C: the replays stop with us
            pool.shutdown(wait=False, cancel_futures=True)
            terminate([p for p in procs if p.poll() is None], 10.0)


def _signal_table(result: CheckResult) -> None:
    print(f"{'signal':<22}{'frames':>7}{'max |Δ|':>13}{'at frame':>10}{'tolerance':>11}  ")
    for name, s in result.signals.items():
        at = "-" if s.at_frame is None else str(s.at_frame)
        verdict = "ok" if s.ok else f"OUT OF TOLERANCE from frame {s.first_out}"
        print(
            f"{name:<22}{s.frames:>7}{s.max_abs_deviation:>13.3g}{at:>10}"
            f"{s.tolerance:>11.3g}  {verdict}"
        )


def _suite_table(results: list[CheckResult]) -> None:
    """One row per recording: frames, the first deviation, the largest deviation relative to
    its tolerance, the result."""
    width = max([len("recording"), *(len(Path(r.recording).name) for r in results)])
    print(
        f"{'recording':<{width}}  {'frames':>7}  {'first deviation':<28}  "
        f"{'worst |Δ|/tol':<30}  result"
    )
    for r in results:
        first = (
            "-"
            if r.first_deviation is None
            else (f"{r.first_deviation.frame} {r.first_deviation.signal}")
        )
        worst = max(
            r.signals.items(),
            key=lambda kv: kv[1].max_abs_deviation / kv[1].tolerance if kv[1].tolerance else 0.0,
            default=None,
        )
        ratio = "-"
        if worst is not None:
            name, s = worst
            rel = s.max_abs_deviation / s.tolerance if s.tolerance else float("inf")
            ratio = f"{rel:.3g} {name}"
        print(
            f"{Path(r.recording).name:<{width}}  {r.recomputed:>3}/{r.frames:<3} "
            f" {first:<28}  {ratio:<30}  {r.result}"
        )
    for r in results:
        if (why := r.failure_text()) and r.result != "fail":
            print(f"{Path(r.recording).name}: {why}")


def replay(args: argparse.Namespace) -> int:
    try:
        files = recordings_in(args.recordings)
        tolerances = parse_tolerances(args.tolerance)
        parse_overrides(args.set)
    except (ValueError, ConfigError) as exc:
        print(f"vservo replay: {exc}", file=sys.stderr)
        return EXIT_REFUSED
    if len(files) > 1 and (args.record or args.realtime or not args.check):
        print(
            "vservo replay: several recordings are a suite: --check, without --record or "
            "--realtime",
            file=sys.stderr,
        )
        return EXIT_REFUSED
    if args.record and Path(args.record).exists():
        print(f"vservo replay: {args.record} exists already", file=sys.stderr)
        return EXIT_REFUSED
    started = time.monotonic()
    if len(files) == 1:
        path = files[0]
        print(f"replaying {path} …", flush=True)
        result = replay_one(
            path,
            check=args.check,
            realtime=args.realtime,
            record=args.record,
            sets=args.set,
            tolerances=tolerances,
            robot=args.robot,
            endpoint=args.endpoint,
            log=print if args.verbose else None,
        )
        results = [result]
        if result.result in ("refused", "error"):
            print(f"vservo replay: {result.reason}", file=sys.stderr, flush=True)
        else:
            print(
                f"{result.recomputed} of {result.frames} frames recomputed in "
                f"{result.elapsed_s:.1f} s ({result.mode} run, replayed {result.replayed})"
            )
            _signal_table(result)
            if result.missing:
                more = " …" if len(result.missing) > 10 else ""
                print(f"frames without a recomputed command: {result.missing[:10]}{more}")
            if args.record:
                print(f"recording     {args.record}")
    else:
        print(f"checking {len(files)} recordings, {args.jobs} at a time …", flush=True)

        def progress(r: CheckResult) -> None:
            print(f"  {r.result:<8} {r.recording}", flush=True)

        results = check_suite(files, args, progress)
        _suite_table(results)
    suite = SuiteResult.of(results, round(time.monotonic() - started, 3))
    write_json(args.json, suite, say=False)
    if not args.check:
        # without --check a deviation is no failure: the run was replayed
        return EXIT_PASS if suite.exit_code == EXIT_DEVIATION else suite.exit_code
    if args.set:
        print(
            f"what if {' '.join(args.set)}: the deviation above is the result (an open-loop "
            "replay: the recorded images, the new features and commands; not what the robot "
            "would have done next)"
        )
    verdict = "within tolerance" if suite.all_passed else "FAILED"
    if len(results) == 1 and results[0].result in ("refused", "error"):
        verdict = results[0].result
    if args.set and len(results) == 1 and results[0].result == "what-if":
        first = results[0].first_deviation
        verdict = "what-if: " + (
            "stays within tolerance"
            if first is None
            else f"leaves the recording at frame {first.frame} ({first.signal})"
        )
    if len(results) > 1:
        verdict += f" ({suite.passed} of {len(results)} passed)"
    print(f"check: {verdict}")
    if len(results) == 1 and results[0].result == "fail":
        print(f"first deviation: {results[0].failure_text()}")
    return suite.exit_code


def add_parser(sub: Any, robot_default: str, endpoint_default: str) -> None:
    p = sub.add_parser("replay", help="feed recordings back through today's pipeline")
    p.add_argument(
        "recordings",
        nargs="+",
        metavar="RECORDING",
        help="the .rrd files (later .partN.rrd segments are included) or folders of them",
    )
    p.add_argument("--check", action="store_true", help="exit 1 unless within tolerance")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", action="store_true", help="one frame per command (default)")
    g.add_argument("--realtime", action="store_true", help="frames at the scenario's rate")
    p.add_argument("--record", default=None, help="record the replayed run here")
    p.add_argument("--json", default=None, help="write the comparison as JSON")
    p.add_argument(
        "--tolerance",
        action="append",
        default=[],
        metavar="SIGNAL=VALUE",
        help="absolute tolerance of a signal (command, command/<axis>, servo/mean_px, "
        "servo/error_norm)",
    )
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="what if: replay the recorded images through a changed setting (open loop)",
    )
    p.add_argument(
        "--jobs",
        type=int,
        default=os.cpu_count() or 1,
        help="recordings checked at once (default: the cores)",
    )
    p.add_argument("--robot", default=robot_default)
    p.add_argument("--endpoint", default=endpoint_default)
    p.add_argument("--verbose", action="store_true", help="show the services' logs")
    p.set_defaults(func=replay)


__all__ = ["CheckResult", "SuiteResult", "add_parser", "recordings_in", "replay", "replay_one"]
