"""``vservo bench …``: benchmarks that print a table and save their numbers as JSON.

``features`` (``deploy/bench_vision.py``): detector quality and speed on real photographs.
``loop``: per-stage latency (render, detect, match, estimate, control, transport) and
image→command latency (median, p99) in real-time mode, and lockstep iterations per second.
"""

from __future__ import annotations

import argparse
import io
import json
import os
import platform
import random
import socket
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from deploy.runner import RunOptions, run
from deploy.supervisor import Supervisor
from shared.bus import DEFAULT_ENDPOINT
from shared.messages import Command, Image, Matches, ServoError


def machine() -> dict[str, Any]:
    """What the numbers were measured on."""
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def write_json(path: str | None, data: dict[str, Any]) -> None:
    """Save a benchmark's numbers at ``--json PATH`` (if given) and say where."""
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(data, indent=2) + "\n")
        print(f"\nwrote {path}")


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


def stamp_arrivals(inbox: Any, arrivals: dict[int, float], done: threading.Event) -> None:
    """Until ``done``: record when each message's ``seq`` is first handed over (perf_counter).
    Run one thread per stream: a shared polling loop would add its own period to the
    measured latency."""
    while not done.is_set():
        msg = inbox.get(timeout=0.1)
        if msg is not None:
            arrivals.setdefault(msg.seq, time.perf_counter())


def _percentiles(values: list[float]) -> dict[str, float | None]:
    if not values:
        return {"median": None, "p90": None, "p99": None, "n": 0}
    a = np.asarray(values)
    return {
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "n": len(values),
    }


def bench_realtime(
    scenario: str, seconds: float, robot: str, endpoint: str, overrides: list[str]
) -> dict[str, Any]:
    """Run the stack in real time for ``seconds`` and measure, in this process, when each
    frame's image and command arrive (one clock)."""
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
    done = threading.Event()

    sup.open()
    try:
        keys = sup.bus.keys
        images = sup.bus.subscribe({keys.image: Image}, depth=4096)
        commands = sup.bus.subscribe({keys.command: Command}, depth=4096)
        matches = sup.bus.subscribe({keys.matches: Matches}, depth=4096)
        errors = sup.bus.subscribe({keys.servo_error: ServoError}, depth=4096)
        sup.start()
        threads = [
            threading.Thread(target=stamp_arrivals, args=(images, image_at, done), daemon=True),
            threading.Thread(target=stamp_arrivals, args=(commands, command_at, done), daemon=True),
        ]
        for t in threads:
            t.start()
        end = time.monotonic() + seconds
        while time.monotonic() < end:
            time.sleep(0.2)
            for m in matches.drain():
                for k, v in m.timings_ms.items():
                    stages.setdefault(k, []).append(v)
            for e in errors.drain():
                stages.setdefault("control", []).append(e.control_ms)
        done.set()
        for t in threads:
            t.join(timeout=1.0)
        restarts = sup.restarts()
    finally:
        done.set()
        sup.stop()
    latency = [(command_at[s] - image_at[s]) * 1e3 for s in command_at if s in image_at]
    stage = {k: _percentiles(v) for k, v in stages.items()}
    processing = sum(
        (stage[k]["median"] or 0.0)
        for k in ("detect", "match", "estimate", "control")
        if k in stage
    )
    e2e = _percentiles(latency)
    transport = (e2e["median"] - processing) if e2e["median"] is not None else None
    return {
        "image_to_command_ms": e2e,
        "stage_ms": stage,
        "transport_ms": transport,
        "frames": len(image_at),
        "commands": len(command_at),
        "restarts": restarts,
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
        "machine": machine(),
        "lockstep": {
            "iterations": lock.summary["iterations"],
            "iterations_per_s": lock.iterations_per_s,
            "stage_ms": lock.summary["stage_ms"],
        },
        "realtime": rt,
    }
    print()
    print(f"{'stage':<22}{'lockstep median':>16}{'real-time median':>18}{'real-time p99':>15}")
    for name in ("render", "detect", "match", "estimate", "control"):
        rs = rt["stage_ms"].get(name, {})
        print(
            f"{name + ' (ms)':<22}{lock.summary['stage_ms'].get(name, float('nan')):>16.2f}"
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
        f"(real time: {rt['frames']} frames, {rt['commands']} commands)"
    )
    write_json(args.json, result)
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("bench", help="benchmarks (print a table, --json saves it)")
    bsub = p.add_subparsers(dest="bench", required=True)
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

    from deploy import bench_servo, bench_vision, campaign, faults, soak  # they import from here

    bench_vision.add_parsers(bsub)
    bench_servo.add_parsers(bsub)
    campaign.add_parsers(bsub)
    faults.add_parsers(bsub)
    soak.add_parsers(bsub)
