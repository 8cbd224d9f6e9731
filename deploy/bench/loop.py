"""``vservo bench loop``: per-stage latency (render, detect, match, estimate, control,
transport) and image→command latency (median, p99) in real-time mode,
and lockstep iterations per second.
"""

from __future__ import annotations

import argparse
import io
import os
from pathlib import Path
from typing import Any

from vservo.deploy.bench.common import machine_info, percentiles, stamp_arrivals
from vservo.deploy.output import write_json
from vservo.deploy.runner import RunOptions, run
from vservo.deploy.supervisor import Supervisor
from vservo.shared.bus import DEFAULT_ENDPOINT
from vservo.shared.messages import Command, Image, Matches, ServoError


def bench_realtime(
    scenario: str, seconds: float, robot: str, endpoint: str, overrides: list[str]
) -> dict[str, Any]:
    """Run the stack in real time for ``seconds`` and measure, in this process (the stack's
    router, one clock), when each frame's image and command arrive."""
    sup = Supervisor(
        scenario,
        robot=robot,
        endpoint=endpoint,
        overrides=[*overrides, 'run.mode="realtime"'],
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
        sup.start()
        sup.wait(timeout=seconds)  # the measurement; a service failing for good ends it
        for m in matches.drain():
            for k, v in m.timings_ms.items():
                stages.setdefault(k, []).append(v)
        for e in errors.drain():
            stages.setdefault("control", []).append(e.control_ms)
        restarts = sup.restarts()
        cpu_latency = sup.cpu_latency.status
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
    return {
        "image_to_command_ms": e2e,
        "stage_ms": stage,
        "transport_ms": transport,
        "frames": len(image_at),
        "commands": len(command_at),
        "restarts": restarts,
        "cpu_latency": cpu_latency,
    }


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
    print(f"real time: {args.scenario}, {args.seconds:.0f} s …", flush=True)
    rt = bench_realtime(args.scenario, args.seconds, args.robot, args.endpoint, args.set)
    result = {
        "benchmark": "loop",
        "scenario": args.scenario,
        "overrides": args.set,
        "machine": machine_info(),
        "lockstep": {
            "iterations": lock.summary.iterations,
            "iterations_per_s": lock.iterations_per_s,
            "stage_ms": lock.summary.stage_ms,
        },
        "realtime": rt,
    }
    print()
    print(f"{'stage':<22}{'lockstep median':>16}{'real-time median':>18}{'real-time p99':>15}")
    for name in ("render", "detect", "match", "estimate", "control"):
        rs = rt["stage_ms"].get(name, {})
        print(
            f"{name + ' (ms)':<22}{lock.summary.stage_ms.get(name, float('nan')):>16.2f}"
            f"{(rs.get('median') or float('nan')):>18.2f}{(rs.get('p99') or float('nan')):>15.2f}"
        )
    e2e = rt["image_to_command_ms"]
    print(f"{'transport (ms)':<22}{'':>16}{(rt['transport_ms'] or float('nan')):>18.2f}")
    print(
        f"{'image→command (ms)':<22}{'':>16}{(e2e['median'] or float('nan')):>18.2f}"
        f"{(e2e['p99'] or float('nan')):>15.2f}"
    )
    print(
        f"lockstep iterations/s: {lock.iterations_per_s or float('nan'):.2f}   "
        f"(real time: {rt['frames']} frames, {rt['commands']} commands; "
        f"CPU wake-up latency {rt['cpu_latency']})"
    )
    write_json(args.json, result)
    return 0


def add_parser(bsub: Any) -> None:
    loop = bsub.add_parser("loop", help="stage and end-to-end latency, lockstep rate")
    loop.add_argument("--scenario", default="paper-exp1")
    loop.add_argument("--iterations", type=int, default=80)
    loop.add_argument("--seconds", type=float, default=20.0)
    loop.add_argument("--json", default=None)
    loop.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help='scenario overrides for both runs, e.g. camera.renderer="tiny"',
    )
    loop.add_argument("--robot", default="bench")
    loop.add_argument("--endpoint", default=os.environ.get("VSERVO_ENDPOINT", DEFAULT_ENDPOINT))
    loop.set_defaults(func=cmd_loop)
