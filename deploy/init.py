"""``vservo init TEMPLATE [OUT]``: a scenario for a real robot to copy and edit — the packaged
templates (``deploy/templates``): ``turtlebot`` (a differential-drive ROS 2 robot) and
``moveit-arm`` (an eye-in-hand arm through MoveIt Servo). Each line a user must measure or
edit says so; docs/ros2.md walks through them."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path
from typing import Any

from vservo.deploy.catalogue import TEMPLATE_DIR, template_names


def cmd_init(args: argparse.Namespace) -> int:
    out = Path(args.out or f"{args.template}.toml")
    if out.exists():
        print(f"vservo init: {out} exists already: choose another name", file=sys.stderr)
        return 1
    out.write_text((TEMPLATE_DIR / f"{args.template}.toml").read_text(encoding="utf-8"))
    print(f"wrote {out}: edit the lines marked MEASURE and EDIT, then take the goal image with")
    print(f"  vservo capture {out.parent / 'goal.png'} --scenario {out}")
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("init", help="write a scenario template for a real robot, to edit")
    p.add_argument("template", choices=template_names())
    p.add_argument("out", nargs="?", default=None, help="the file to write (default TEMPLATE.toml)")
    p.set_defaults(func=cmd_init)
