"""``vservo replay RUN.rrd``: the recorded camera frames (and states) go back on Zenoh in
place of the simulator and the camera while the supervisor runs today's features and
controller services; with ``--check`` the recomputed commands and errors are compared with
the recorded ones.

Tolerances (``TOLERANCES``): lockstep replay of an unchanged pipeline on the same machine
reproduces the recorded numbers exactly; the tolerances absorb floating-point differences
between machines and libraries, not algorithm changes:
- each velocity component: 1e-3 (m/s or rad/s, absolute);
- ``servo/mean_px``: 0.05 px (absolute); ``servo/error_norm``: 1e-3 (absolute, normalised
  image units);
- every recorded frame must get a recomputed command (lockstep).
Real-time replay drops frames by design (latest wins): ``--check`` then compares the frames
that did get a command and does not require all.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import tempfile
import time
from pathlib import Path
from typing import Any, Literal

from vservo.deploy.catalogue import REPLAY_STACK, load_stack
from vservo.deploy.supervisor import Supervisor, SupervisorError
from vservo.shared.bus import DEFAULT_ENDPOINT, Inbox
from vservo.shared.config import ASSET_DIR, ConfigError, Ros2Config, scenario_from_toml, to_toml
from vservo.shared.messages import Command, ServoError
from vservo.shared.recording import COMMAND_NAMES, RecordingError, read_run
from vservo.shared.recording import entities as E

TOLERANCES = {"command": 1e-3, E.MEAN_PX: 0.05, E.ERROR_NORM: 1e-3}
STALL_S = 60.0  # no new command for this long: the replay failed
TRAILING_S = 2.0  # real time: how long the last frames may trail the replay's end
WAKE_S = 0.5  # at most this long between two looks at the stack while messages wait


def _scenario_file(toml_text: str, mode: Literal["lockstep", "realtime"], folder: Path) -> Path:
    """The recorded scenario, made runnable without the files it named: the reference comes
    from the recording, and no rendering happens, so a texture that is not found is replaced
    by the packaged one."""
    sc = scenario_from_toml(toml_text)
    texture = sc.target.texture
    if not (Path(texture).is_file() or (ASSET_DIR / texture).is_file()):
        texture = "astronaut.png"
    sc = dataclasses.replace(
        sc,
        target=dataclasses.replace(sc.target, texture=texture),
        features=dataclasses.replace(sc.features, reference_image=""),
        run=dataclasses.replace(sc.run, mode=mode),
        # the recorded frames come from replay, whatever camera took them; nothing goes out
        # to a ROS 2 graph
        camera=dataclasses.replace(sc.camera, source="sim", intrinsics="auto", device=""),
        ros2=Ros2Config(),
    )
    path = folder / "replayed-scenario.toml"
    path.write_text(to_toml(sc), encoding="utf-8")
    return path


def _compare(
    recorded: dict[str, dict[int, float]], computed: dict[str, dict[int, float]], frames: list[int]
) -> dict[str, Any]:
    signals: dict[str, Any] = {}
    for name, rec in sorted(recorded.items()):
        tol = TOLERANCES["command"] if name.startswith(E.command("")) else TOLERANCES.get(name)
        if tol is None:
            continue
        got = computed.get(name, {})
        common = [f for f in frames if f in rec and f in got]
        dev = max((abs(got[f] - rec[f]) for f in common), default=0.0)
        worst = max(common, key=lambda f: abs(got[f] - rec[f]), default=None)
        signals[name] = {
            "frames": len(common),
            "max_abs_deviation": dev,
            "at_frame": worst,
            "tolerance": tol,
            "ok": dev <= tol,
        }
    return signals


def replay(args: argparse.Namespace) -> int:
    path = Path(args.recording)
    try:
        run = read_run(path)
    except RecordingError as exc:
        print(f"vservo replay: {exc}", file=sys.stderr)
        return 2
    if run.scenario_toml is None or run.reference is None:
        print(f"vservo replay: {path}: no scenario or reference image recorded", file=sys.stderr)
        return 2
    if run.truncated:
        names = ", ".join(str(p) for p in run.truncated)
        print(f"vservo replay: {names} cut short; replaying the frames before the cut")
    mode: Literal["lockstep", "realtime"] = "realtime" if args.realtime else "lockstep"
    frames = run.frames
    with tempfile.TemporaryDirectory(prefix="vservo-replay-") as tmp:
        try:
            scenario = _scenario_file(run.scenario_toml, mode, Path(tmp))
        except ConfigError as exc:
            print(f"vservo replay: {path}: {exc}", file=sys.stderr)
            return 2
        stack = load_stack(REPLAY_STACK)
        if not args.record:
            stages = tuple(tuple(n for n in st if n != "recorder") for st in stack.stages)
            services = {k: v for k, v in stack.services.items() if k != "recorder"}
            stack = dataclasses.replace(
                stack, stages=tuple(st for st in stages if st), services=services
            )
        service_args = {"replay": ["--input", str(path.resolve()), "--mode", mode]}
        if args.record:
            out = Path(args.record)
            if out.exists():
                print(f"vservo replay: {out} exists already", file=sys.stderr)
                return 2
            out.parent.mkdir(parents=True, exist_ok=True)
            service_args["recorder"] = ["--output", str(out)]
        quiet = not args.verbose
        sup = Supervisor(
            str(scenario),
            robot=args.robot,
            endpoint=args.endpoint,
            stack=stack,
            service_args=service_args,
            log=(lambda line: None) if quiet else print,
        )
        computed: dict[str, dict[int, float]] = {}
        print(f"replaying {len(frames)} frames of {path} ({mode}) …", flush=True)
        started = time.monotonic()
        try:
            sup.open()
            keys = sup.bus.keys
            inbox: Inbox[Command | ServoError] = sup.bus.subscribe(
                {keys.command: Command, keys.servo_error: ServoError}, depth=4096
            )
            sup.start()
            last_new = time.monotonic()
            done_frames: set[int] = set()  # frames with their command
            error_frames: set[int] = set()  # frames with their servo error
            trailing_until: float | None = None  # real time: the replay is done; wait so long

            def take(msg: Command | ServoError) -> bool:
                """Record one message; True if a frame got its first command."""
                if isinstance(msg, ServoError):
                    computed.setdefault(E.MEAN_PX, {})[msg.seq] = msg.mean_px
                    computed.setdefault(E.ERROR_NORM, {})[msg.seq] = msg.error_norm
                    error_frames.add(msg.seq)
                    return False
                for n, v in zip(COMMAND_NAMES[msg.model], msg.values, strict=True):
                    computed.setdefault(E.command(n), {})[msg.seq] = float(v)
                fresh = msg.seq not in done_frames
                done_frames.add(msg.seq)
                return fresh

            def all_in() -> bool:
                """Lockstep: every frame has its command and its servo error (they travel on
                two keys, and the command, sent express, may overtake the error). Real time
                (frames are skipped): the last frame has both, or the replay is done and
                ``TRAILING_S`` has passed since."""
                wanted = set(frames) if mode == "lockstep" else set(frames[-1:])
                if wanted <= done_frames and wanted <= error_frames:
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
                        f"no new command for {STALL_S:.0f} s after frame "
                        f"{max(done_frames, default=-1)}"
                    )
            if args.record and done_frames & error_frames:
                sup.wait_for_recorder(max(done_frames & error_frames))
        except SupervisorError as exc:
            print(f"vservo replay: {exc}", file=sys.stderr)
            for row in sup.table():
                print(
                    f"  {row['name']:<11} {row['state']:<10} restarts {row['restarts']}",
                    file=sys.stderr,
                )
            return 3
        finally:
            sup.shutdown()  # also on Ctrl-C: the stack stops before the interrupt goes on
    elapsed = time.monotonic() - started
    signals = _compare(run.series, computed, frames)
    missing = [f for f in frames if f not in done_frames]
    complete = not missing or mode == "realtime"
    ok = complete and all(s["ok"] for s in signals.values())
    print(f"{len(done_frames)} of {len(frames)} frames recomputed in {elapsed:.1f} s")
    print(f"{'signal':<22}{'frames':>7}{'max |Δ|':>13}{'at frame':>10}{'tolerance':>11}  ")
    for name, s in signals.items():
        at = "-" if s["at_frame"] is None else str(s["at_frame"])
        print(
            f"{name:<22}{s['frames']:>7}{s['max_abs_deviation']:>13.3g}{at:>10}"
            f"{s['tolerance']:>11.3g}  {'ok' if s['ok'] else 'OUT OF TOLERANCE'}"
        )
    if missing and mode == "lockstep":
        more = " …" if len(missing) > 10 else ""
        print(f"frames without a recomputed command: {missing[:10]}{more}")
    if args.record:
        print(f"recording     {args.record}")
    result = {
        "recording": str(path),
        "mode": mode,
        "frames": len(frames),
        "recomputed": len(done_frames),
        "missing": missing,
        "signals": signals,
        "tolerances": TOLERANCES,
        "within_tolerance": ok,
    }
    if args.json:
        Path(args.json).parent.mkdir(parents=True, exist_ok=True)
        Path(args.json).write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    if args.check:
        print("check: " + ("within tolerance" if ok else "FAILED"))
        return 0 if ok else 1
    return 0


def add_parser(sub: Any, robot_default: str, endpoint_default: str) -> None:
    p = sub.add_parser("replay", help="feed a recording back through today's pipeline")
    p.add_argument("recording", help="the .rrd file (later .partN.rrd segments are included)")
    p.add_argument("--check", action="store_true", help="exit 1 unless within tolerance")
    g = p.add_mutually_exclusive_group()
    g.add_argument("--lockstep", action="store_true", help="one frame per command (default)")
    g.add_argument("--realtime", action="store_true", help="frames at the scenario's rate")
    p.add_argument("--record", default=None, help="record the replayed run here")
    p.add_argument("--json", default=None, help="write the comparison as JSON")
    p.add_argument("--robot", default=robot_default)
    p.add_argument("--endpoint", default=endpoint_default)
    p.add_argument("--verbose", action="store_true", help="show the services' logs")
    p.set_defaults(func=replay)


__all__ = ["DEFAULT_ENDPOINT", "add_parser", "replay"]
