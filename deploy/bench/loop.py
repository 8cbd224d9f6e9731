"""``vservo bench loop``: the servo loop's speed and cost.

- Lockstep: iterations per second and the median of each stage.
- Real time, once with the stack's CPU wake-up latency request held and once without it
  (``--pairs N`` alternates them A B B A): per-stage latency (render, detect, match,
  estimate, control), image→command latency (median, p99, stamped in this process, the
  stack's hub: one clock), transport (image→command less the stages), frames the features
  stage skipped (it takes the latest image: at ``--rate-hz`` above what detection keeps up
  with it drops the older ones), start-up (``Supervisor.start`` to the first command at the
  hub, warm: caches filled, kernels compiled), CPU time (user + system, ms) per camera frame
  of every process of the stack and of the hub, and each process's share of a core while the
  stack idles between runs (nothing should spin while it waits).
"""

from __future__ import annotations

import argparse
import dataclasses
import io
import os
import statistics
import time
from pathlib import Path
from typing import Any

from vservo.deploy.bench.common import fmt, machine_info, percentiles, stamp_arrivals
from vservo.deploy.catalogue import load_stack
from vservo.deploy.output import write_json
from vservo.deploy.processes import cpu_seconds
from vservo.deploy.runner import RunOptions, run
from vservo.deploy.supervisor import Supervisor
from vservo.shared.bus import DEFAULT_ENDPOINT
from vservo.shared.config.stack import NO_CPU_LATENCY_REQUEST
from vservo.shared.messages import Command, Image, Matches, ServoError

HUB = "hub"  # the bench's own process: the stack's router and the supervisor
WARM_UP_S = 1.0  # after the first command, before the CPU is counted
VARIANTS = ("held", "none")  # the CPU request held (the stack file's), and no request


def _cpu(sup: Supervisor) -> dict[str, float]:
    """CPU seconds so far of every child of the stack, and of this process."""
    out = {name: cpu_seconds(c.proc.pid) for name, c in sup.children.items() if c.proc}
    out[HUB] = time.process_time()
    return out


def bench_realtime(
    scenario: str,
    seconds: float,
    robot: str,
    endpoint: str,
    overrides: list[str],
    *,
    rate_hz: float = 10.0,
    cpu_latency: bool = True,
    idle_s: float = 5.0,
) -> dict[str, Any]:
    """Run the stack in real time at ``rate_hz`` for ``seconds`` after its first command
    and measure it (see the module docstring); ``cpu_latency`` False runs it without the
    stack file's CPU wake-up latency request."""
    stack = load_stack()
    if not cpu_latency:
        stack = dataclasses.replace(stack, cpu_latency_us=NO_CPU_LATENCY_REQUEST)
    sup = Supervisor(
        scenario,
        robot=robot,
        endpoint=endpoint,
        stack=stack,
        overrides=[*overrides, 'run.mode="realtime"', f"run.rate_hz={rate_hz}"],
        service_args={"recorder": ["--output", str(Path("runs") / "bench-loop.rrd")]},
        log=lambda line: None,
    )
    Path("runs").mkdir(exist_ok=True)
    for old in Path("runs").glob("bench-loop*.rrd"):  # throwaway recordings of this bench
        old.unlink()
    image_at: dict[int, float] = {}
    command_at: dict[int, float] = {}
    stages: dict[str, list[float]] = {}

    sup.open()
    try:
        keys = sup.bus.keys
        stamp_arrivals(sup.bus, keys.image, Image, image_at)
        stamp_arrivals(sup.bus, keys.command, Command, command_at)
        matches = sup.bus.subscribe({keys.matches: Matches}, depth=4096)
        errors = sup.bus.subscribe({keys.servo_error: ServoError}, depth=4096)
        began = time.perf_counter()
        sup.start()
        sup.wait(lambda: bool(command_at), timeout=120.0)
        startup = (min(command_at.values()) - began) if command_at else None
        sup.wait(timeout=WARM_UP_S)
        cpu0, frames0 = _cpu(sup), len(image_at)
        sup.wait(timeout=seconds)  # the measurement; a service failing for good ends it
        cpu1, frames1 = _cpu(sup), len(image_at)
        counters = {r["name"]: r["counters"] for r in sup.table()}
        for m in matches.drain():
            for k, v in m.timings_ms.items():
                stages.setdefault(k, []).append(v)
        for e in errors.drain():
            stages.setdefault("control", []).append(e.control_ms)
        restarts = sup.restarts()
        cpu_latency_status = sup.cpu_latency.status
        sup.idle()  # every loop ends; the processes wait for the next run
        idle0 = _cpu(sup)
        t0 = time.monotonic()
        sup.wait(timeout=idle_s)
        idle1, idle_wall = _cpu(sup), time.monotonic() - t0
    finally:
        sup.shutdown()
    latency = [(command_at[s] - image_at[s]) * 1e3 for s in list(command_at) if s in image_at]
    stage = {k: percentiles(v) for k, v in stages.items()}
    processing = sum(
        (stage[k]["median"] or 0.0)
        for k in ("detect", "match", "estimate", "control")
        if k in stage
    )
    e2e = percentiles(latency)
    transport = (e2e["median"] - processing) if e2e["median"] is not None else None
    frames = frames1 - frames0
    per_frame = {
        name: (1e3 * (cpu1[name] - cpu0[name]) / frames) if frames else None for name in cpu1
    }
    return {
        "rate_hz": rate_hz,
        "image_to_command_ms": e2e,
        "stage_ms": stage,
        "transport_ms": transport,
        "frames": len(image_at),
        "commands": len(command_at),
        "features_skipped": counters.get("features", {}).get("inbox_dropped", 0),
        "startup_s": startup,
        "cpu_ms_per_frame": {
            **per_frame,
            "total": sum(v for v in per_frame.values() if v is not None) if frames else None,
        },
        "idle_cpu_pct": {
            name: 100.0 * (idle1[name] - idle0[name]) / idle_wall for name in idle1 if name in idle0
        },
        "restarts": restarts,
        "cpu_latency": cpu_latency_status,
    }


def _median(runs: list[dict[str, Any]], *path: str) -> float | None:
    """The median over ``runs`` of the value at ``path`` (None where none has it)."""
    values = []
    for r in runs:
        v: Any = r
        for p in path:
            v = v.get(p) if isinstance(v, dict) else None
        if isinstance(v, int | float):
            values.append(float(v))
    return statistics.median(values) if values else None


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """The medians over the real-time runs of one variant that the table shows."""
    stages = {k for r in runs for k in r["stage_ms"]}
    services = {k for r in runs for k in r["cpu_ms_per_frame"]}
    return {
        "runs": len(runs),
        "image_to_command_ms": {
            q: _median(runs, "image_to_command_ms", q) for q in ("median", "p90", "p99")
        },
        "stage_ms": {k: _median(runs, "stage_ms", k, "median") for k in sorted(stages)},
        "stage_p99_ms": {k: _median(runs, "stage_ms", k, "p99") for k in sorted(stages)},
        "transport_ms": _median(runs, "transport_ms"),
        "features_skipped": _median(runs, "features_skipped"),
        "frames": _median(runs, "frames"),
        "startup_s": _median(runs, "startup_s"),
        "cpu_ms_per_frame": {k: _median(runs, "cpu_ms_per_frame", k) for k in sorted(services)},
        "idle_cpu_pct": {
            k: _median(runs, "idle_cpu_pct", k) for k in sorted(services) if k != "total"
        },
        "cpu_latency": sorted({r["cpu_latency"] for r in runs}),
    }


def order_of(pairs: int) -> list[str]:
    """The variants to run, A B B A …: neither always comes first."""
    out: list[str] = []
    for i in range(pairs):
        out += list(VARIANTS) if i % 2 == 0 else list(reversed(VARIANTS))
    return out


def cmd_loop(args: argparse.Namespace) -> int:
    print(f"lockstep: {args.scenario}, {args.iterations} iterations at most …", flush=True)
    Path("runs").mkdir(exist_ok=True)
    for old in Path("runs").glob("bench-lockstep*.rrd"):  # throwaway recordings of this bench
        old.unlink()
    lock = run(
        RunOptions(
            scenario=args.scenario,
            max_iterations=args.iterations,
            record=str(Path("runs") / "bench-lockstep.rrd"),
            robot=args.robot,
            endpoint=args.endpoint,
            # keep going past convergence: the rate is what is measured
            overrides=[*args.set, "control.convergence_frames=100000"],
            quiet_services=True,
        ),
        out=io.StringIO(),
    )
    runs: dict[str, list[dict[str, Any]]] = {v: [] for v in VARIANTS}
    for variant in order_of(args.pairs):
        print(
            f"real time at {args.rate_hz:g} Hz, CPU request {variant}: {args.scenario}, "
            f"{args.seconds:.0f} s …",
            flush=True,
        )
        runs[variant].append(
            bench_realtime(
                args.scenario,
                args.seconds,
                args.robot,
                args.endpoint,
                args.set,
                rate_hz=args.rate_hz,
                cpu_latency=variant == "held",
                idle_s=args.idle_seconds,
            )
        )
    realtime = {v: summarise(rs) for v, rs in runs.items()}
    result = {
        "benchmark": "loop",
        "scenario": args.scenario,
        "overrides": args.set,
        "rate_hz": args.rate_hz,
        "machine": machine_info(),
        "lockstep": {
            "iterations": lock.summary.iterations,
            "iterations_per_s": lock.iterations_per_s,
            "stage_ms": lock.summary.stage_ms,
        },
        "realtime": realtime,
        "realtime_runs": runs,
    }
    print()
    print(format_table(result))
    write_json(args.json, result)
    return 0


def format_table(result: dict[str, Any]) -> str:
    """The bench's table: lockstep and both real-time variants side by side (medians over
    the runs of each)."""
    lock, held, none = result["lockstep"], result["realtime"]["held"], result["realtime"]["none"]
    head = "real time: median / p99"
    lines = [
        f"{'':<26}{'lockstep':>10}  {head + ', request held':>32}  {head + ', no request':>30}",
    ]

    def both(a: Any, b: Any, spec: str) -> str:
        return f"{fmt(a, spec) + ' / ' + fmt(b, spec):>32}"

    for name in ("render", "detect", "match", "estimate", "control"):
        cells = [
            both(v["stage_ms"].get(name), v["stage_p99_ms"].get(name), ".2f") for v in (held, none)
        ]
        lines.append(
            f"{name + ' (ms)':<26}{fmt(lock['stage_ms'].get(name), '.2f'):>10}  "
            f"{cells[0]}  {cells[1]:>30}"
        )
    e = [v["image_to_command_ms"] for v in (held, none)]
    lines.append(
        f"{'image→command (ms)':<26}{'':>10}  {both(e[0]['median'], e[0]['p99'], '.2f')}  "
        f"{both(e[1]['median'], e[1]['p99'], '.2f'):>30}"
    )
    for label, key, spec in (
        ("transport (ms)", "transport_ms", ".2f"),
        ("frames skipped", "features_skipped", ".0f"),
        ("start-up to command (s)", "startup_s", ".2f"),
    ):
        lines.append(f"{label:<26}{'':>10}  {fmt(held[key], spec):>32}  {fmt(none[key], spec):>30}")
    names = [k for k in held["cpu_ms_per_frame"] if k != "total"]
    for label, key, spec in (
        ("CPU ms per frame", "cpu_ms_per_frame", ".1f"),
        ("idle, % of a core", "idle_cpu_pct", ".2f"),
    ):
        lines.append(f"{label}:")
        for name in [*names, "total"] if key == "cpu_ms_per_frame" else names:
            lines.append(
                f"{'  ' + name:<26}{'':>10}  {fmt(held[key].get(name), spec):>32}  "
                f"{fmt(none[key].get(name), spec):>30}"
            )
    lines.append(
        f"lockstep iterations/s: {fmt(lock['iterations_per_s'], '.2f')}   real time at "
        f"{result['rate_hz']:g} Hz, {held['runs']} + {none['runs']} runs "
        f"({held['frames']:.0f} frames each); CPU wake-up latency: "
        f"{'; '.join(held['cpu_latency'])} / {'; '.join(none['cpu_latency'])}"
    )
    return "\n".join(lines)


def add_parser(bsub: Any) -> None:
    loop = bsub.add_parser("loop", help="stage and end-to-end latency, CPU, lockstep rate")
    loop.add_argument("--scenario", default="paper-exp1")
    loop.add_argument("--iterations", type=int, default=80)
    loop.add_argument("--seconds", type=float, default=20.0, help="each real-time run")
    loop.add_argument("--rate-hz", type=float, default=10.0, help="the camera's rate")
    loop.add_argument(
        "--pairs", type=int, default=1, help="real-time runs with and without the request"
    )
    loop.add_argument("--idle-seconds", type=float, default=5.0, help="idle CPU measured")
    loop.add_argument("--json", default=None)
    loop.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="scenario overrides for every run, e.g. features.max_features=1000",
    )
    loop.add_argument("--robot", default="bench")
    loop.add_argument("--endpoint", default=os.environ.get("VSERVO_ENDPOINT", DEFAULT_ENDPOINT))
    loop.set_defaults(func=cmd_loop)
