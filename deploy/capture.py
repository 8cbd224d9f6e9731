"""``vservo capture OUT.png``: the goal image, from the scenario's camera as it is now — with
the robot at its goal. A camera that is not ROS (``camera.source = "opencv"``, or
``--device``): one frame of the device, after the few a camera needs to set its exposure; a
ROS 2 camera: one image of its topic (as ``vservo ros2 capture``); the simulator: its view
of the goal. It prints the ``[camera]`` section the image goes with."""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys
import threading
from pathlib import Path
from typing import Any

import numpy as np

from vservo.deploy import ros2
from vservo.deploy.catalogue import load_scenario
from vservo.deploy.output import save_goal_image
from vservo.shared.bus import DEFAULT_ENDPOINT, Bus, BusConfig, BusError
from vservo.shared.config import ConfigError, Scenario
from vservo.shared.devices.video import STALL_S, Frame, VideoSource
from vservo.shared.geometry.lens import Lens
from vservo.shared.runtime import parse_overrides

SKIP_FRAMES = 5  # a live camera's first frames, while its exposure settles


def _from_device(sc: Scenario) -> np.ndarray:
    lens, got, frames = Lens.of_config(sc.camera), threading.Event(), []
    want = 1 if Path(sc.camera_device).is_file() else SKIP_FRAMES + 1  # a file's first frame

    def take(frame: Frame) -> None:
        frames.append(frame)
        if len(frames) >= want:
            got.set()

    with VideoSource(sc.camera_device, lens.width, lens.height, take) as video:
        if not got.wait(STALL_S * 2):
            video.check()
            raise ConfigError(f"camera.device {sc.camera.device!r} gave too few frames")
    return frames[-1].pixels


def _from_ros2(
    sc: Scenario, endpoint: str, timeout: float
) -> tuple[np.ndarray | None, Lens | None]:
    """One image and camera_info of the scenario's ROS 2 camera, through the robot's router
    (``ros2.router``) or, without one, vservo's hub at ``endpoint``."""
    cfg = sc.ros2
    with Bus(BusConfig(connect=(cfg.router or endpoint,), name="operator")) as bus:
        return ros2.capture(bus, cfg, cfg.image, cfg.camera_info, timeout)


def _from_sim(sc: Scenario) -> np.ndarray:
    from vservo.shared.sim.scene import Scene

    with Scene(sc) as scene:
        return scene.render_goal()[1]


def cmd_capture(args: argparse.Namespace) -> int:
    # The scenario may name the goal image this command is to take: it need not exist yet.
    sc = load_scenario(args.scenario).with_overrides(**parse_overrides(args.set))
    if args.device:
        cam = dataclasses.replace(sc.camera, source="opencv", device=args.device)
        sc = dataclasses.replace(sc, camera=cam)
    lens: Lens | None = Lens.of_config(sc.camera)
    source = {
        "opencv": f"camera.device {sc.camera.device}",
        "ros2": "camera_info",
        "sim": "the simulated camera",
    }[sc.camera.source]
    try:
        if sc.camera.source == "opencv":
            pixels: np.ndarray | None = _from_device(sc)
        elif sc.camera.source == "ros2":
            pixels, lens = _from_ros2(sc, args.endpoint, args.timeout)
        else:
            pixels = _from_sim(sc)
    except BusError as exc:
        print(f"vservo capture: {exc}", file=sys.stderr)
        return 1
    if pixels is None:
        print(f"vservo capture: no image from {source} within {args.timeout:g} s", file=sys.stderr)
        return 1
    return save_goal_image("capture", args.out, pixels, lens, source)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("capture", help="save the goal image from the scenario's camera")
    p.add_argument("out", help="the PNG file to write")
    p.add_argument("--scenario", default="paper-exp1", help="scenario name or TOML file")
    p.add_argument("--device", default=None, help="an OpenCV camera: index, device, file, URL")
    p.add_argument("--set", action="append", default=[], metavar="SECTION.FIELD=VALUE")
    p.add_argument("--timeout", type=float, default=5.0, help="seconds to wait (ROS 2)")
    p.add_argument(
        "--endpoint",
        default=os.environ.get("VSERVO_ENDPOINT", DEFAULT_ENDPOINT),
        help="vservo's hub, where a ROS 2 camera is without ros2.router",
    )
    p.set_defaults(func=cmd_capture)
