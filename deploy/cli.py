"""The ``vservo`` command: ``run``, ``check``, ``up``, ``status``, ``servo``, ``capture``,
``replay``, ``view``, ``report``, ``export``, ``ros2``, ``bench``."""

from __future__ import annotations

import argparse
import importlib
import json
import logging
import os
import sys
from typing import NoReturn

from vservo.deploy import interrupt
from vservo.deploy.catalogue import scenario_names
from vservo.deploy.output import write_json
from vservo.deploy.runner import (
    EXIT_STOPPED,
    RunFailed,
    RunOptions,
    format_check,
    format_summary,
    run,
)
from vservo.deploy.status import query_status
from vservo.deploy.supervisor import SupervisorError, add_profile_argument
from vservo.deploy.up import add_up_arguments, run_foreground
from vservo.shared.bus import DEFAULT_ENDPOINT
from vservo.shared.config import ConfigError


def cmd_run(args: argparse.Namespace) -> int:
    opts = RunOptions(
        scenario=args.scenario,
        max_iterations=args.max_iterations,
        realtime=args.realtime,
        record=args.record,
        runs_dir=args.runs_dir,
        robot=args.robot,
        endpoint=args.endpoint,
        overrides=args.set,
        profile=args.profile,
        quiet_services=not args.verbose,
        view=args.view,
        check=args.command == "check",
    )
    try:
        result = run(opts)
    except (RunFailed, SupervisorError) as exc:
        print(f"vservo {args.command}: {exc}", file=sys.stderr)
        return 3
    if opts.check:
        assert result.preflight is not None
        print(format_check(result.preflight))
        print(f"recording     {result.summary.recording}")
    else:
        print(format_summary(result))
    write_json(args.json, result.summary, say=False)
    if args.json:
        print(f"summary       {args.json}")
    if opts.check:
        return 0 if result.preflight is not None and result.preflight.passed else EXIT_STOPPED
    if result.summary.stopped:
        return EXIT_STOPPED
    return 0 if result.summary.converged else 1


def cmd_status(args: argparse.Namespace) -> int:
    try:
        answer = query_status(args.robot, args.endpoint, args.timeout, args.profile)
    except SupervisorError as exc:
        print(f"vservo status: {exc}", file=sys.stderr)
        return 1
    if answer is None:
        print(
            f"vservo status: no supervisor answered for robot {args.robot!r} on {args.endpoint}",
            file=sys.stderr,
        )
        return 1
    if args.json:
        print(json.dumps(answer, indent=2))
        return 0
    print(
        f"robot {answer['robot']}   scenario {answer['scenario']} ({answer.get('mode', '?')})"
        f"   CPU wake-up latency {answer.get('cpu_latency', 'unknown')}"
    )
    print(f"{'service':<12}{'pid':>8}  {'state':<11}{'restarts':>8}{'seq':>8}  rejected")
    for row in answer["services"]:
        rejected = ", ".join(f"{k.rsplit('/', 1)[-1]} {v}" for k, v in row["rejected"].items())
        print(
            f"{row['name']:<12}{row['pid'] or '-':>8}  {row['state']:<11}{row['restarts']:>8}"
            f"{row['seq'] if row['seq'] is not None else '-':>8}  {rejected or '0'}"
        )
    for row in answer["services"]:
        if row.get("reason"):
            print(f"{row['name']}: last restart after {row['reason']}")
        for topic, note in (row.get("notes") or {}).items():
            print(f"{row['name']}: {topic} {note}")
    if answer.get("failure"):
        print(f"failure: {answer['failure']}")
    return 0


# Commands whose module defines them, by name (and whether its ``add_parser`` takes the robot
# and endpoint defaults). A command line imports only the module of its own command: `vservo
# run` or `vservo status` loads no rerun, numba or bench (a second less at each start).
MODULE_COMMANDS = {
    "servo": True,
    "bench": False,
    "replay": True,
    "view": False,
    "report": False,
    "export": False,
    "ros2": False,
    "capture": False,
    "init": False,
}
OWN_COMMANDS = ("run", "check", "up", "status")


def build_parser(command: str | None = None) -> argparse.ArgumentParser:
    """Every command's options and defaults; with ``command`` (one of ``OWN_COMMANDS`` or
    ``MODULE_COMMANDS``) only that command's module is imported and added besides this
    module's own commands."""
    parser = argparse.ArgumentParser(prog="vservo", description=__doc__)
    sub = parser.add_subparsers(dest="command", required=True)
    robot_default = os.environ.get("VSERVO_ROBOT", "robot0")
    endpoint_default = os.environ.get("VSERVO_ENDPOINT", DEFAULT_ENDPOINT)

    p = sub.add_parser("run", help="run a scenario headless until convergence or the limit")
    _run_arguments(p, robot_default, endpoint_default)
    p = sub.add_parser(
        "check", help="the pre-flight check: probe each axis a little, report, servo nothing"
    )
    _run_arguments(p, robot_default, endpoint_default)

    p = sub.add_parser("up", help="run the stack in the foreground until Ctrl-C")
    add_up_arguments(p)
    p.set_defaults(func=run_foreground)

    p = sub.add_parser("status", help="ask the running supervisor for its services")
    p.add_argument("--robot", default=robot_default)
    p.add_argument("--endpoint", default=endpoint_default)
    p.add_argument("--json", action="store_true")
    p.add_argument("--timeout", type=float, default=3.0)
    add_profile_argument(p)
    p.set_defaults(func=cmd_status)

    for name, takes_defaults in MODULE_COMMANDS.items():
        if command is not None and command != name:
            continue
        module = importlib.import_module(f"vservo.deploy.{name}")
        if takes_defaults:
            module.add_parser(sub, robot_default, endpoint_default)
        else:
            module.add_parser(sub)
    return parser


def _run_arguments(p: argparse.ArgumentParser, robot_default: str, endpoint_default: str) -> None:
    """The options of ``vservo run`` and ``vservo check``."""
    p.add_argument(
        "--scenario",
        default="paper-exp1",
        help=f"scenario name or TOML file (known: {', '.join(scenario_names())})",
    )
    p.add_argument("--max-iterations", type=int, default=None)
    p.add_argument("--json", default=None, help="write the summary JSON here")
    p.add_argument(
        "--record", default=None, help="recording path (default runs/<scenario>-<time>.rrd)"
    )
    p.add_argument("--realtime", action="store_true", help="real-time mode instead of lockstep")
    p.add_argument("--runs-dir", default="runs")
    p.add_argument("--robot", default=robot_default)
    p.add_argument("--endpoint", default=endpoint_default)
    add_profile_argument(p)
    p.add_argument(
        "--set",
        action="append",
        default=[],
        metavar="SECTION.FIELD=VALUE",
        help="override a scenario field, e.g. --set control.gain=0.5",
    )
    p.add_argument("--verbose", action="store_true", help="show the services' logs")
    p.add_argument(
        "--view", action="store_true", help="also stream live to a rerun viewer (web if no display)"
    )
    p.set_defaults(func=cmd_run)


def main(argv: list[str] | None = None) -> int:
    argv = sys.argv[1:] if argv is None else argv
    first = argv[0] if argv else None
    known = first in MODULE_COMMANDS or first in OWN_COMMANDS
    args = build_parser(first if known else None).parse_args(argv)
    interrupt.install()
    try:
        code: int = args.func(args)
    except ConfigError as exc:
        print(f"vservo: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:  # what it started was stopped on the way out (finally blocks)
        name = " ".join(x for x in (args.command, getattr(args, "bench", None)) if x)
        print(f"\nvservo {name}: interrupted; everything it started is stopped", file=sys.stderr)
        interrupt.exit_interrupted()
    return code


def run_and_exit() -> NoReturn:
    """The ``vservo`` command (its console script, and ``python -m vservo.deploy.cli``):
    ``main``, then the process ends at once with its exit code, stdio and logging flushed,
    without finalising the interpreter. Native threads (Zenoh's runtime, rerun's) can still
    touch Python objects of closed sessions while it finalises; CPython 3.11 ends such a
    thread with ``pthread_exit``, whose unwinding through their Rust frames aborts the
    process ("FATAL: exception not rethrown", exit −6) after a command that succeeded. Every
    file, recording and stack a command opens is closed before ``main`` returns."""
    code = main()
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except OSError:  # a reader that went away (`vservo … | head`): nothing to flush to
            pass
    logging.shutdown()
    os._exit(code)


if __name__ == "__main__":
    run_and_exit()
