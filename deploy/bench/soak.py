"""``vservo bench soak``: the stack in real time for minutes, with the camera faster than the
features stage, watched over time.

The simulator ticks at ``--rate-hz`` (default 30 Hz, above what detection sustains on a small
machine), so the camera renders more frames than the features service can take: its inbox is
latest-wins (depth 1) and the frames it skips are counted. The robot servos to the goal and
stays there; every frame still goes through the whole pipeline. Every ``--window-s`` this
prints and keeps, per window:

- the resident memory (VmRSS, MB) of each service process, from ``/proc``;
- the services' inbox gauges from their status heartbeat: messages queued now (worst
  service) and frames skipped so far by the features stage;
- frames published by the camera and by the features stage in the window;
- state→command latency percentiles (ms) of the frames commanded in the window: from the
  simulator state's arrival here to the command's for the same tick (one clock).

Summary: per-service RSS growth from the end of the first window to the end (the first window
is warm-up: imports, JIT caches, first buffers), latency p50 of the last window over the
first's. Recordings use JPEG frames and are deleted afterwards unless ``--keep``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

from vservo.deploy.bench.common import machine_info, percentiles, stamp_arrivals
from vservo.deploy.output import write_json
from vservo.deploy.processes import free_endpoint
from vservo.deploy.supervisor import Supervisor, recording_args
from vservo.shared.messages import Command, State


def rss_mb(pid: int | None) -> float | None:
    """Resident set size of a process in MB (None if it is gone)."""
    if pid is None:
        return None
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def soak(
    *,
    minutes: float,
    rate_hz: float,
    window_s: float,
    scenario: str,
    robot: str,
    endpoint: str,
    folder: Path,
    keep: bool = False,
    echo: Any = print,
) -> dict[str, Any]:
    """Run the soak; return the windows and the summary (see the module docstring)."""
    folder.mkdir(parents=True, exist_ok=True)
    recording = folder / "soak.rrd"
    for old in folder.glob("soak*.rrd"):
        old.unlink()
    sup = Supervisor(
        scenario,
        robot=robot,
        endpoint=endpoint,
        overrides=['run.mode="realtime"', f"run.rate_hz={rate_hz}", 'recording.images="jpeg"'],
        service_args=recording_args(recording),
        log=lambda line: echo(line) if "[supervisor]" in line else None,  # restarts, kills
    )
    state_at: dict[int, float] = {}
    command_at: dict[int, float] = {}

    windows: list[dict[str, Any]] = []
    sup.open()
    try:
        keys = sup.bus.keys
        stamp_arrivals(sup.bus, keys.state, State, state_at)
        stamp_arrivals(sup.bus, keys.command, Command, command_at)
        sup.start()
        started = time.monotonic()
        end = started + 60.0 * minutes
        published = {"camera": 0, "features": 0}
        seen_commands: set[int] = set()
        echo(
            f"{'t s':>6}  {'RSS MB: ' + ' '.join(n[:4] for n in sup.children):<40}"
            f"{'queued':>7}{'skipped':>9}{'cam fr':>8}{'feat fr':>8}"
            f"{'p50 ms':>8}{'p90 ms':>8}{'p99 ms':>8}"
        )
        while time.monotonic() < end and not sup.failure:
            sup.wait(timeout=max(0.0, min(window_s, end - time.monotonic())))  # one window
            rows = {r["name"]: r for r in sup.table()}
            rss = {name: rss_mb(row["pid"]) for name, row in rows.items()}
            counters = {name: row["counters"] for name, row in rows.items()}
            new = sorted(s for s in list(command_at) if s not in seen_commands and s in state_at)
            seen_commands.update(new)
            latency = [(command_at[s] - state_at[s]) * 1e3 for s in new]
            frames = {}
            for name in published:
                total = counters.get(name, {}).get("published", 0)
                frames[name], published[name] = total - published[name], total
            w = {
                "t_s": time.monotonic() - started,
                "rss_mb": rss,
                "queued_max": max((c.get("inbox_queued", 0) for c in counters.values()), default=0),
                "queued": {n: c.get("inbox_queued", 0) for n, c in counters.items()},
                "features_skipped": counters.get("features", {}).get("inbox_dropped", 0),
                "frames": frames,
                "latency_ms": percentiles(latency),
                "restarts": sum(r["restarts"] for r in rows.values()),
            }
            windows.append(w)
            lat = w["latency_ms"]
            mem = " ".join(f"{v:4.0f}" if v is not None else "   –" for v in rss.values())
            echo(
                f"{w['t_s']:6.0f}  {mem:<40}{w['queued_max']:>7}{w['features_skipped']:>9}"
                f"{frames['camera']:>8}{frames['features']:>8}"
                + "".join(f"{v:8.1f}" if v is not None else "       –" for v in lat.values())
            )
            # Only what later windows need stays in memory.
            for s in [s for s in list(state_at) if s < (new[-1] if new else 0) - 1000]:
                state_at.pop(s, None)
                command_at.pop(s, None)
        failure = sup.failure
    finally:
        sup.shutdown()  # the stamping subscriptions end with the bus
        recording.with_suffix(".sim-state").unlink(missing_ok=True)
        if not keep:
            for old in folder.glob("soak*.rrd"):
                old.unlink()
    growth: dict[str, float | None] = {}
    if len(windows) >= 2:
        for name in windows[0]["rss_mb"]:
            a, b = windows[0]["rss_mb"][name], windows[-1]["rss_mb"][name]
            growth[name] = None if a is None or b is None else 100.0 * (b - a) / a
    first = windows[0]["latency_ms"]["median"] if windows else None
    last = windows[-1]["latency_ms"]["median"] if windows else None
    return {
        "minutes": minutes,
        "rate_hz": rate_hz,
        "window_s": window_s,
        "windows": windows,
        "rss_growth_pct": growth,
        "latency_p50_last_over_first": (last / first) if first and last else None,
        "failure": failure,
    }


def cmd_soak(args: argparse.Namespace) -> int:
    print(
        f"soak: {args.scenario} in real time at {args.rate_hz:g} Hz for {args.minutes:g} min, "
        f"a line every {args.window_s:g} s",
        flush=True,
    )
    result = soak(
        minutes=args.minutes,
        rate_hz=args.rate_hz,
        window_s=args.window_s,
        scenario=args.scenario,
        robot=args.robot,
        endpoint=args.endpoint or free_endpoint(),
        folder=Path(args.out),
        keep=args.keep,
        echo=lambda line: print(line, flush=True),
    )
    growth = ", ".join(
        f"{n} {'–' if g is None else f'{g:+.1f} %'}" for n, g in result["rss_growth_pct"].items()
    )
    print(f"\nRSS growth after the first window: {growth}")
    ratio = result["latency_p50_last_over_first"]
    print(f"latency p50, last window / first: {'–' if ratio is None else f'{ratio:.2f}'}")
    if result["failure"]:
        print(f"failure: {result['failure']}")
    write_json(args.json, {"benchmark": "soak", "machine": machine_info(), **result})
    return 1 if result["failure"] else 0


def add_parser(bsub: Any) -> None:
    p = bsub.add_parser("soak", help="real time for minutes: memory, queues, latency over time")
    p.add_argument("--minutes", type=float, default=5.0)
    p.add_argument("--rate-hz", type=float, default=30.0, help="simulator/camera rate")
    p.add_argument("--window-s", type=float, default=15.0, help="one line per window")
    p.add_argument("--scenario", default="paper-exp1")
    p.add_argument("--robot", default="soak")
    p.add_argument("--endpoint", default=None, help="default: a free loopback port")
    p.add_argument("--out", default="runs", help="folder for the (deleted) recording")
    p.add_argument("--keep", action="store_true", help="keep the recording")
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_soak)
