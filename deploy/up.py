"""``vservo up``: the stack in the foreground until SIGINT/SIGTERM, recorded, optionally
watched live (also ``python -m vservo.deploy.up``)."""

from __future__ import annotations

import argparse
import os
import signal
import sys
import time
from pathlib import Path

from vservo.deploy.catalogue import load_stack
from vservo.deploy.supervisor import (
    Supervisor,
    SupervisorError,
    add_profile_argument,
    recording_args,
)
from vservo.shared.bus import DEFAULT_ENDPOINT
from vservo.shared.runtime import SignalLatch


def run_foreground(args: argparse.Namespace) -> int:
    """``vservo up``: run the stack until SIGINT/SIGTERM; non-zero if a service keeps failing."""
    run_dir = Path(args.runs_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    stamp = time.strftime("%Y%m%d-%H%M%S")
    name = Path(args.scenario).stem
    recording = Path(args.record) if args.record else run_dir / f"{name}-{stamp}.rrd"
    service_args = recording_args(recording)
    if args.view:
        from vservo.deploy.view import start_live_viewer

        _, viewer_url, where = start_live_viewer()
        service_args["recorder"] += ["--viewer", viewer_url]
        print(f"[supervisor] {where}", flush=True)
    supervisor = Supervisor(
        args.scenario,
        robot=args.robot,
        endpoint=args.endpoint,
        join=args.connect,
        stack=load_stack(args.stack) if args.stack else None,
        overrides=args.set,
        service_args=service_args,
        profile=args.profile,
    )

    def on_signal(signum: int) -> None:
        supervisor.log(f"[supervisor] {signal.Signals(signum).name}: stopping the stack")
        supervisor.request_shutdown()

    latch = SignalLatch(on_signal)
    latch.install()
    try:
        supervisor.start()
    except SupervisorError as exc:
        print(f"vservo up: {exc}", file=sys.stderr)
        return 130 if latch.received is not None else 1
    where = f"joined {args.connect}" if args.connect else f"on {args.endpoint}"
    names = ", ".join(supervisor.stack.order)
    recorded = f"; recording to {recording}" if "recorder" in supervisor.stack.order else ""
    print(
        f"[supervisor] {names} up {where} (robot {args.robot}){recorded}; CPU wake-up latency "
        f"{supervisor.cpu_latency.status}; Ctrl-C stops it",
        flush=True,
    )
    if "controller" in supervisor.stack.order and supervisor.config.starts_paused:
        print(
            f"[supervisor] servoing is paused (a real camera: run.start): `vservo servo resume "
            f"--robot {args.robot}` starts it, `vservo servo pause` holds the robot again",
            flush=True,
        )
    supervisor.wait()
    supervisor.shutdown()
    recording.with_suffix(".sim-state").unlink(missing_ok=True)
    if supervisor.failure:
        print(f"vservo up: {supervisor.failure}", file=sys.stderr)
        return 1
    if latch.received is not None:
        print(f"vservo up: interrupted; the stack is stopped ({recording})", file=sys.stderr)
        return 130
    return 0


def add_up_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--scenario", default="paper-exp1", help="scenario name or TOML file")
    parser.add_argument("--robot", default=os.environ.get("VSERVO_ROBOT", "robot0"))
    parser.add_argument(
        "--endpoint",
        default=os.environ.get("VSERVO_ENDPOINT", DEFAULT_ENDPOINT),
        help=f"Zenoh endpoint the stack listens on (default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--connect",
        default=None,
        metavar="ENDPOINT",
        help="join the network another host's supervisor hosts there, instead of hosting it",
    )
    add_profile_argument(parser)
    parser.add_argument(
        "--stack", default=None, help="stack file: which services run here (default all)"
    )
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    parser.add_argument("--record", default=None, help="recording path (.rrd)")
    parser.add_argument("--runs-dir", default="runs", help="where recordings go (default runs/)")
    parser.add_argument(
        "--view", action="store_true", help="also stream live to a rerun viewer (web if no display)"
    )


if __name__ == "__main__":
    parser = argparse.ArgumentParser(prog="python -m vservo.deploy.up")
    add_up_arguments(parser)
    raise SystemExit(run_foreground(parser.parse_args()))
