"""``vservo ros2 graph`` lists the ROS 2 graph as rmw_zenoh announces it (what ``ros2 node
list`` and ``ros2 topic info -v`` show), and ``vservo ros2 capture OUT.png`` takes the goal
image from a ROS 2 camera — both without a ROS installation."""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict
from typing import Any

import numpy as np

from vservo.deploy.output import save_goal_image
from vservo.shared.bus import DEFAULT_ENDPOINT, Bus, BusConfig, BusError
from vservo.shared.config import Ros2Config
from vservo.shared.geometry.lens import Lens
from vservo.shared.keys import ROS2_GRAPH
from vservo.shared.ros2 import convert
from vservo.shared.ros2.node import Input, Ros2Node
from vservo.shared.ros2.wire import CAMERA_INFO, DISTROS, IMAGE, SENSOR_QOS

KINDS = {"NN": "node", "MP": "publisher", "MS": "subscription", "SS": "service", "SC": "client"}


def parse_token(token: str) -> dict[str, str] | None:
    """The parts of an rmw_zenoh liveliness token, names demangled; None if it is not one."""
    parts = token.split("/")
    if len(parts) < 9 or parts[0] != ROS2_GRAPH or parts[5] not in KINDS:
        return None
    out = {
        "domain": parts[1],
        "zid": parts[2],
        "node_id": parts[3],
        "id": parts[4],
        "kind": KINDS[parts[5]],
        "namespace": parts[7].replace("%", "/").rstrip("/"),
        "node": parts[8],
    }
    if len(parts) >= 13:
        out.update(topic=parts[9].replace("%", "/"), type=parts[10], hash=parts[11], qos=parts[12])
    return out


def graph(bus: Bus, domain_id: int, timeout: float = 1.0) -> dict[str, Any]:
    """{"nodes": [fully qualified names], "topics": {topic: {"type", "publishers",
    "subscriptions"}}} of the domain."""
    nodes: set[str] = set()
    topics: defaultdict[str, dict[str, Any]] = defaultdict(
        lambda: {"type": "", "publishers": [], "subscriptions": []}
    )
    for token in bus.tokens(f"{ROS2_GRAPH}/{domain_id}/**", timeout):
        p = parse_token(token)
        if p is None:
            continue
        name = f"{p['namespace']}/{p['node']}"
        if p["kind"] == "node":
            nodes.add(name)
        elif p["kind"] in ("publisher", "subscription"):
            entry = topics[p["topic"]]
            entry["type"] = p["type"]
            entry[p["kind"] + "s"].append(name)
    return {"nodes": sorted(nodes), "topics": dict(sorted(topics.items()))}


def _bus(args: argparse.Namespace) -> Bus:
    return Bus(BusConfig(connect=(args.router,), name="operator"))


def cmd_graph(args: argparse.Namespace) -> int:
    try:
        with _bus(args) as bus:
            g = graph(bus, args.domain_id, args.timeout)
    except BusError as exc:
        print(f"vservo ros2 graph: {exc}", file=sys.stderr)
        return 1
    print("nodes:")
    for n in g["nodes"]:
        print(f"  {n}")
    print("topics:")
    for topic, t in g["topics"].items():
        print(
            f"  {topic}  [{t['type']}]  publishers {len(t['publishers'])}, "
            f"subscriptions {len(t['subscriptions'])}"
        )
    return 0


def capture(
    bus: Bus, cfg: Ros2Config, image: str, camera_info: str, timeout: float
) -> tuple[np.ndarray | None, Lens | None]:
    """One image of a ROS 2 camera (RGB) and the camera its camera_info describes (None for
    what did not come within ``timeout`` seconds)."""
    node = Ros2Node.of(bus, cfg, "vservo_capture")
    inbox = node.subscribe(
        {
            image: Input(IMAGE, convert.image_pixels, SENSOR_QOS),
            camera_info: Input(
                CAMERA_INFO, lambda m: convert.lens_of_camera_info(m, cfg.rectified), SENSOR_QOS
            ),
        },
        depth=8,
    )
    deadline, pixels, lens = time.monotonic() + timeout, None, None
    while pixels is None or lens is None:
        sample = inbox.get(max(0.0, deadline - time.monotonic()))
        if sample is None:
            break
        if sample.topic == image:
            pixels = sample.value
        else:
            lens = sample.value
    return pixels, lens


def cmd_capture(args: argparse.Namespace) -> int:
    cfg = Ros2Config(domain_id=args.domain_id, namespace=args.namespace, distro=args.distro)
    try:
        with _bus(args) as bus:
            pixels, lens = capture(bus, cfg, args.image, args.camera_info, args.timeout)
            rejected = bus.rejected()
    except BusError as exc:
        print(f"vservo ros2 capture: {exc}", file=sys.stderr)
        return 1
    if pixels is None:
        print(
            f"vservo ros2 capture: no image on {args.image} within {args.timeout:.0f} s "
            f"(rejected: {rejected or 'none'})",
            file=sys.stderr,
        )
        return 1
    if lens is None:
        print(f"no camera_info on {args.camera_info} within {args.timeout:.0f} s")
    return save_goal_image("ros2 capture", args.out, pixels, lens, args.camera_info)


def add_parser(sub: Any) -> None:
    p = sub.add_parser("ros2", help="the ROS 2 graph, and the goal image from a ROS 2 camera")
    rsub = p.add_subparsers(dest="ros2_command", required=True)
    for name, func, what in (
        ("graph", cmd_graph, "list the nodes and topics"),
        ("capture", cmd_capture, "save one image of a ROS 2 camera"),
    ):
        q = rsub.add_parser(name, help=what)
        q.add_argument(
            "--router",
            default=DEFAULT_ENDPOINT,
            help="the ROS 2 graph's Zenoh router (rmw_zenohd, or the vservo hub)",
        )
        q.add_argument("--domain-id", type=int, default=0)
        q.add_argument("--timeout", type=float, default=5.0, help="seconds to wait")
        q.set_defaults(func=func)
        if name == "capture":
            q.add_argument("out", help="the PNG file to write")
            q.add_argument("--namespace", default="")
            q.add_argument("--image", default="image_raw")
            q.add_argument("--camera-info", default="camera_info")
        q.add_argument("--distro", choices=DISTROS, default="jazzy", help="the robot's ROS 2")
