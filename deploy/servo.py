"""``vservo servo pause|resume|check``: tell a running stack's controller to hold the robot
still, to servo, or to run the pre-flight check (then hold); waits until the controller says
it did (its status), and for ``check`` prints the check's report."""

from __future__ import annotations

import argparse
import sys
import time
from typing import Any

from vservo.deploy.runner import EXIT_STOPPED, format_check
from vservo.deploy.supervisor import add_profile_argument, profile_files
from vservo.shared.bus import Bus, BusConfig, BusError
from vservo.shared.messages import PreflightReport, ServoRequest, Status

# The controller's state once a request took effect (``Status.notes["servo"]``).
TAKES_EFFECT = {"pause": ("paused",), "resume": ("running", "checking"), "check": ("checking",)}
CHECK_TIMEOUT_S = 120.0


def _state(status: Status) -> str:
    return status.notes.get("servo", "").split(":", 1)[0]


def cmd_servo(args: argparse.Namespace) -> int:
    _, service_file = profile_files(args.profile)
    conf = BusConfig(
        robot=args.robot, connect=(args.endpoint,), config_file=service_file, name="operator"
    )
    try:
        with Bus(conf) as bus:
            return _request(bus, args)
    except BusError as exc:
        print(f"vservo servo: {exc}", file=sys.stderr)
        return 1


def _request(bus: Bus, args: argparse.Namespace) -> int:
    statuses = bus.subscribe({bus.keys.status("controller"): Status}, depth=64)
    reports = bus.subscribe({bus.keys.preflight: PreflightReport}, depth=4)
    pub = bus.publisher(bus.keys.servo_request)
    if not pub.wait_for_subscribers(args.timeout):
        print(
            f"vservo servo: no controller of robot {args.robot!r} listens on {args.endpoint}",
            file=sys.stderr,
        )
        return 1
    pub.put(ServoRequest(seq=0, stamp=time.time(), action=args.action, by="vservo servo"))
    deadline = time.monotonic() + args.timeout
    state = note = ""
    while state not in TAKES_EFFECT[args.action]:
        status = statuses.get(max(0.0, deadline - time.monotonic()))
        if status is None:
            said = state or "nothing"
            print(
                f"vservo servo: the controller did not {args.action} within "
                f"{args.timeout:g} s (it says {said})",
                file=sys.stderr,
            )
            return 1
        state, note = _state(status), status.notes.get("servo", "")
    print(f"servo {note}")
    if args.action != "check":
        return 0
    report = reports.get(CHECK_TIMEOUT_S)
    if report is None:
        print(f"vservo servo: no pre-flight report within {CHECK_TIMEOUT_S:g} s", file=sys.stderr)
        return 1
    print(format_check(report))
    return 0 if report.passed else EXIT_STOPPED


def add_parser(sub: Any, robot_default: str, endpoint_default: str) -> None:
    p = sub.add_parser(
        "servo", help="pause or resume servoing on a running stack, or run its pre-flight check"
    )
    p.add_argument("action", choices=sorted(TAKES_EFFECT))
    p.add_argument("--robot", default=robot_default)
    p.add_argument("--endpoint", default=endpoint_default)
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait (default 5)")
    add_profile_argument(p)
    p.set_defaults(func=cmd_servo)
