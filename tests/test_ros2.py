"""vservo on a ROS 2 graph over rmw_zenoh, with real processes on a loopback hub. The ROS 2
side of each test is written from the wire format (ros2/rmw_zenoh docs/design.md), with
Zenoh and rosbags directly, not with vservo's own ROS 2 code: golden key expressions, the
33-byte attachment packed by hand, payloads (de)serialised by rosbags."""

from __future__ import annotations

import struct
import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
import zenoh
from rosbags.typesys import Stores, get_typestore

from tests.conftest import gather, resend_until_answered, wait_for
from vservo.deploy.catalogue import SCENARIO_DIR
from vservo.deploy.ros2 import graph, parse_token
from vservo.shared.bus import Bus, BusConfig
from vservo.shared.config import Scenario
from vservo.shared.geometry.camera import project, target_corners
from vservo.shared.geometry.homography import transfer
from vservo.shared.geometry.kinematics import ground_to_camera
from vservo.shared.messages import Command, Matches, ServoError, Status
from vservo.shared.sim.scene import Scene

TS: Any = get_typestore(Stores.ROS2_JAZZY)
TWIST_KEY = "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/" + (
    "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
)
IMAGE_KEY = "0/image_raw/sensor_msgs::msg::dds_::Image_/" + (
    "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
)
INFO_KEY = "0/camera_info/sensor_msgs::msg::dds_::CameraInfo_/" + (
    "RIHS01_b3dfd68ff46c9d56c80fd3bd4ed22c7a4ddce8c8348f2f59c299e73118e7e275"
)
GID = bytes(range(16))
HOLONOMIC = ("--set", "robot.holonomic=true")  # paper-exp1's planar3 robot on ROS 2
ROS2_CAMERA = (
    *HOLONOMIC,
    "--set",
    "ros2.enabled=true",
    "--set",
    'camera.source="ros2"',
    "--set",
    'run.mode="realtime"',
    "--set",
    f'features.reference_image="{SCENARIO_DIR / "ros2-loop-goal.png"}"',
)


class Peer:
    """A ROS 2 participant from the wire format: a raw Zenoh session joined to the hub, a
    client, or a peer as rmw_zenoh's default session configuration makes one (peer mode,
    listening on a loopback port of its own, gossip scouting, no multicast)."""

    def __init__(self, endpoint: str, mode: str = "client") -> None:
        conf = zenoh.Config()
        conf.insert_json5("mode", f'"{mode}"')
        conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
        conf.insert_json5("scouting/multicast/enabled", "false")
        if mode == "peer":
            conf.insert_json5("listen/endpoints", '["tcp/127.0.0.1:0"]')
            conf.insert_json5("scouting/gossip/enabled", "true")
        self.session = zenoh.open(conf)
        self.samples: list[tuple[str, bytes, bytes | None]] = []
        self._cond = threading.Condition()
        self._publishers: dict[str, zenoh.Publisher] = {}
        self.seq = 0

    def hear(self, key: str) -> None:
        def got(s: zenoh.Sample) -> None:
            att = s.attachment.to_bytes() if s.attachment is not None else None
            with self._cond:
                self.samples.append((str(s.key_expr), s.payload.to_bytes(), att))
                self._cond.notify_all()

        self.session.declare_subscriber(key, zenoh.handlers.Callback(got, indirect=False))

    def wait_token(self, fragment: str, timeout: float = 20.0) -> bool:
        """Wait until this session has heard a liveliness token containing ``fragment``. A
        subscriber is declared before its token, on the same link: once the token is here,
        so is the subscription, and a put from this session reaches it (a client filters
        its puts by the subscriptions it knows)."""
        found = threading.Event()

        def seen(s: zenoh.Sample) -> None:
            if fragment in str(s.key_expr):
                found.set()

        sub = self.session.liveliness().declare_subscriber(
            "@ros2_lv/**", zenoh.handlers.Callback(seen, indirect=False), history=True
        )
        try:
            return found.wait(timeout)
        finally:
            sub.undeclare()

    def put(self, key: str, payload: bytes, attachment: bytes | None = b"") -> None:
        """Publish as rmw_zenoh does for a reliable topic: through a publisher of ``key``
        with congestion control BLOCK, its first sample once the publisher matches a
        subscriber. The tests count every sample they send, and Zenoh's default (DROP: a
        message whose batches are not free within a millisecond is dropped) lost a 0.9 MB
        image under load once — the camera bridge then never saw it."""
        self.seq += 1
        if attachment == b"":  # the 33 bytes of rmw_zenoh: seq, time (int64 LE), 16, GID
            attachment = struct.pack("<qqB", self.seq, time.time_ns(), 16) + GID
        if key not in self._publishers:
            pub = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
            status = lambda: getattr(pub.matching_status, "matching", pub.matching_status)  # noqa: E731
            assert wait_for(status, 20.0), f"nobody hears {key}"
            self._publishers[key] = pub
        self._publishers[key].put(payload, attachment=attachment)

    def wait(self, predicate: Any, timeout: float) -> bool:
        with self._cond:
            return self._cond.wait_for(lambda: predicate(self.samples), timeout=timeout)

    def close(self) -> None:
        self.session.close()


@pytest.fixture(params=["client", "peer"])
def peer(endpoint: str, hub: Bus, request: pytest.FixtureRequest) -> Iterator[Peer]:
    p = Peer(endpoint, request.param)
    yield p
    p.close()


def twists(samples: list[tuple[str, bytes, bytes | None]]) -> list[tuple[float, ...]]:
    out: list[tuple[float, ...]] = []
    for key, payload, att in samples:
        assert key == TWIST_KEY
        assert att is not None and len(att) == 33 and att[16] == 16
        msg = TS.deserialize_cdr(payload, "geometry_msgs/msg/Twist")
        out.append(
            (msg.linear.x, msg.linear.y, msg.linear.z, msg.angular.x, msg.angular.y, msg.angular.z)
        )
    return out


def test_the_bridge_sends_cmd_vel_a_ros2_subscriber_decodes_and_holds_the_robot(
    hub: Bus, peer: Peer, start_service: Any
) -> None:
    peer.hear(TWIST_KEY)
    bridge = start_service(
        "ros2", "--set", "ros2.enabled=true", "--set", "run.stale_command_s=0.3", *HOLONOMIC
    )
    # the graph shows the node and its publisher as rmw_zenoh would announce them
    g = graph(hub, 0)
    assert "/vservo" in g["nodes"], g
    assert g["topics"]["/cmd_vel"]["publishers"] == ["/vservo"], g
    assert g["topics"]["/cmd_vel"]["type"] == "geometry_msgs::msg::dds_::Twist_"
    tokens = [parse_token(t) for t in hub.tokens("@ros2_lv/0/**", 1.0)]
    cmd = next(t for t in tokens if t and t.get("topic") == "/cmd_vel")
    assert cmd["hash"] == TWIST_KEY.rsplit("/", 1)[1] and cmd["kind"] == "publisher"
    errors, commands = hub.publisher(hub.keys.servo_error), hub.publisher(hub.keys.command)
    errors.put(ServoError(seq=0, stamp=0.0, error=np.zeros(4), mean_px=3.0, status="ok"))
    commands.put(Command(seq=0, stamp=0.0, model="planar3", values=np.array([0.1, 0.2, 0.3])))
    # the command, then (no further one within 0.3 s) a zero twist: a stale command stops it
    assert peer.wait(lambda s: len(s) >= 2, 10.0), bridge.output()
    got = twists(peer.samples)
    np.testing.assert_allclose(got[0], [0.2, -0.1, 0.0, 0.0, 0.0, -0.3], atol=1e-12)
    assert got[1] == (0.0,) * 6
    seqs = [int.from_bytes(a[:8], "little") for _, _, a in peer.samples if a]
    assert seqs == [1, 2]
    commands.put(Command(seq=1, stamp=0.1, model="planar3", values=np.array([0.05, 0.0, 0.0])))
    errors.put(ServoError(seq=2, stamp=0.2, error=np.zeros(0), status="lost"))  # target lost
    assert peer.wait(lambda s: len(s) >= 4, 10.0), bridge.output()
    got = twists(peer.samples)
    np.testing.assert_allclose(got[2], [0, -0.05, 0, 0, 0, 0], atol=1e-12)
    assert got[3] == (0.0,) * 6  # the target is lost: hold still at once
    bridge.stop()  # SIGTERM: one last zero twist on the way out
    assert peer.wait(lambda s: len(s) >= 5, 10.0), twists(peer.samples)
    assert twists(peer.samples)[4] == (0.0,) * 6
    assert bridge.wait() == 0, bridge.output()


SERVO_KEY = "0/servo_node/delta_twist_cmds/geometry_msgs::msg::dds_::TwistStamped_/" + (
    "RIHS01_5f0fcd4f81d5d06ad9b4c4c63e3ea51b82d6ae4d0558f1d475229b1121db6f64"
)


def test_an_arms_camera_twist_goes_to_moveit_servo_as_twist_stamped(
    hub: Bus, peer: Peer, start_service: Any
) -> None:
    """docs/arm.md's MoveIt Servo settings: the arm's camera twist, unchanged, as
    TwistStamped in the camera's optical frame on ``/servo_node/delta_twist_cmds``."""
    assert SERVO_KEY.endswith(TS.hash_rihs01("geometry_msgs/msg/TwistStamped"))
    peer.hear(SERVO_KEY)
    bridge = start_service(
        "ros2",
        "--set",
        "ros2.enabled=true",
        "--set",
        "ros2.cmd_vel_stamped=true",
        "--set",
        'ros2.cmd_vel="/servo_node/delta_twist_cmds"',
        "--set",
        'ros2.frame_id="camera_color_optical_frame"',
        "--set",
        "ros2.camera_xyz_m=[0.0, 0.0, 0.0]",
        "--set",
        "ros2.camera_rpy_rad=[0.0, 0.0, 0.0]",
        scenario="arm-visp-tutorial",
    )
    topic = graph(hub, 0)["topics"]["/servo_node/delta_twist_cmds"]
    assert topic["publishers"] == ["/vservo"] and topic["type"].endswith("TwistStamped_")
    values = np.array([0.01, -0.02, 0.03, 0.1, -0.2, 0.3])
    hub.publisher(hub.keys.servo_error).put(
        ServoError(seq=0, stamp=0.0, error=np.zeros(4), mean_px=3.0, status="ok")
    )
    hub.publisher(hub.keys.command).put(Command(seq=0, stamp=0.0, model="camera6", values=values))
    assert peer.wait(lambda s: len(s) >= 1, 10.0), bridge.output()
    key, payload, att = peer.samples[0]
    assert key == SERVO_KEY and att is not None and len(att) == 33
    msg = TS.deserialize_cdr(payload, "geometry_msgs/msg/TwistStamped")
    assert msg.header.frame_id == "camera_color_optical_frame" and msg.header.stamp.sec > 0
    t = msg.twist
    got = [t.linear.x, t.linear.y, t.linear.z, t.angular.x, t.angular.y, t.angular.z]
    np.testing.assert_allclose(got, values, atol=1e-12)
    bridge.stop()  # and on the way out, a zero twist: the arm holds still
    assert peer.wait(lambda s: len(s) >= 2, 10.0)
    last = TS.deserialize_cdr(peer.samples[-1][1], "geometry_msgs/msg/TwistStamped").twist
    assert (last.linear.x, last.linear.y, last.linear.z) == (0.0, 0.0, 0.0)
    assert (last.angular.x, last.angular.y, last.angular.z) == (0.0, 0.0, 0.0)
    assert bridge.wait() == 0, bridge.output()


@pytest.mark.slow
def test_a_humble_robot_is_spoken_to_without_type_hashes(
    hub: Bus, peer: Peer, start_service: Any, goal_view: np.ndarray
) -> None:
    """``ros2.distro = "humble"``: keys and tokens as rmw_zenoh's Humble branch writes them
    (docs/design.md there: ``TypeHashNotSupported`` where Jazzy puts the hash), CDR that
    Humble's typestore reads; a Humble camera's images go through, a Jazzy-hashed one is
    refused and counted."""
    humble_ts: Any = get_typestore(Stores.ROS2_HUMBLE)
    twist_key = "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"
    image_key = "0/image_raw/sensor_msgs::msg::dds_::Image_/TypeHashNotSupported"
    info_key = "0/camera_info/sensor_msgs::msg::dds_::CameraInfo_/TypeHashNotSupported"
    peer.hear(twist_key)
    humble = ("--set", 'ros2.distro="humble"')
    bridge = start_service("ros2", "--set", "ros2.enabled=true", *HOLONOMIC, *humble)
    tokens = [t for t in hub.tokens("@ros2_lv/0/**", 1.0) if "%cmd_vel/" in t]
    assert tokens and tokens[0].endswith("::Twist_/TypeHashNotSupported/::,10:,:,:,,"), tokens
    hub.publisher(hub.keys.command).put(
        Command(seq=0, stamp=0.0, model="planar3", values=np.array([0.1, 0.2, 0.3]))
    )
    assert peer.wait(lambda got: len(got) >= 1, 10.0), bridge.output()
    key, payload, _ = peer.samples[0]
    msg = humble_ts.deserialize_cdr(payload, "geometry_msgs/msg/Twist")
    assert key == twist_key
    np.testing.assert_allclose([msg.linear.x, msg.linear.y], [0.2, -0.1], atol=1e-12)
    statuses = _statuses(hub)
    cam = start_service("ros2_camera", *ROS2_CAMERA, *humble)
    assert peer.wait_token(
        "/MS/%/%/vservo_camera/%image_raw/sensor_msgs::msg::dds_::Image_/TypeHashNotSupported/"
    )
    peer.put(info_key, _info())
    peer.put(IMAGE_KEY, _image(goal_view))  # a Jazzy node's: refused, with the reason
    seen: list[Status] = []

    def published() -> Status | None:
        peer.put(image_key, _image(goal_view))
        gather(seen, statuses)
        cams = [x for x in seen if x.service == "ros2_camera" and x.counters.get("published")]
        return cams[-1] if cams else None

    status = wait_for(published, 30.0, 0.25)
    assert status, cam.output()
    assert status.rejected == {"0/image_raw/*/*": 1}, status.rejected
    assert "set ros2.distro = 'jazzy'" in cam.output(), cam.output()


def test_the_bridge_joins_a_ros2_graphs_own_router(
    hub: Bus, robot: str, start_service: Any
) -> None:
    """``ros2.router``: the ROS 2 side goes to another router (a robot's rmw_zenohd) as a
    client, while vservo's own messages stay on the hub."""
    from vservo.deploy.processes import free_port

    router = f"tcp/127.0.0.1:{free_port()}"
    with Bus(BusConfig(robot="ros", listen=(router,), connect=())) as ros_router:
        peer = Peer(router)
        try:
            peer.hear(TWIST_KEY)
            start_service(
                "ros2", "--set", "ros2.enabled=true", "--set", f'ros2.router="{router}"', *HOLONOMIC
            )
            # The bridge's tokens reach the robot's router on a session of their own: its
            # liveliness token on the hub may come first.
            assert wait_for(lambda: "/vservo" in graph(ros_router, 0, 0.5)["nodes"], 20.0)
            assert graph(hub, 0)["nodes"] == []  # nothing of ROS 2 on vservo's hub
            hub.publisher(hub.keys.command).put(
                Command(seq=0, stamp=0.0, model="unicycle", values=np.array([0.2, 0.4]))
            )
            assert peer.wait(lambda s: len(s) >= 1, 10.0)
            assert twists(peer.samples)[0] == (0.2, 0.0, 0.0, 0.0, 0.0, -0.4)
        finally:
            peer.close()


def _info(
    width: int = 640,
    height: int = 480,
    fx: float = 600.0,
    model: str = "plumb_bob",
    d: tuple[float, ...] = (0.0,) * 5,
) -> bytes:
    cls = TS.types
    msg = cls["sensor_msgs/msg/CameraInfo"](
        header=cls["std_msgs/msg/Header"](
            stamp=cls["builtin_interfaces/msg/Time"](sec=1, nanosec=0), frame_id="cam"
        ),
        height=height,
        width=width,
        distortion_model=model,
        d=np.array(d, dtype=np.float64),
        k=np.array([fx, 0, 319.5, 0, fx, 239.5, 0, 0, 1.0]),
        r=np.eye(3).reshape(-1),
        p=np.zeros(12),
        binning_x=0,
        binning_y=0,
        roi=cls["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )
    return bytes(TS.serialize_cdr(msg, "sensor_msgs/msg/CameraInfo"))


def _image(rgb: np.ndarray, encoding: str = "bgr8", pad: int = 16, **change: Any) -> bytes:
    h, w, _ = rgb.shape
    rows = np.zeros((h, w * 3 + pad), np.uint8)
    rows[:, : w * 3] = (rgb[:, :, ::-1] if encoding == "bgr8" else rgb).reshape(h, w * 3)
    cls = TS.types
    fields = dict(
        header=cls["std_msgs/msg/Header"](
            stamp=cls["builtin_interfaces/msg/Time"](sec=2, nanosec=5), frame_id="cam"
        ),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=w * 3 + pad,
        data=rows.reshape(-1),
    )
    fields.update(change)
    return bytes(TS.serialize_cdr(cls["sensor_msgs/msg/Image"](**fields), "sensor_msgs/msg/Image"))


@pytest.fixture(scope="module")
def goal_view() -> np.ndarray:
    """The view of paper-exp1's world from 5 cm beside the goal (what a camera would see)."""
    sc = Scenario("view").with_overrides(camera={"renderer": "tiny"})
    with Scene(sc) as scene:
        return scene.render(np.array([0.05, 0.0, 0.02]))[0]


def _statuses(hub: Bus) -> Any:
    return hub.subscribe({hub.keys.status_all: Status}, depth=256)


@pytest.mark.slow
def test_a_ros2_camera_drives_the_features_service_and_bad_input_is_counted(
    hub: Bus, peer: Peer, start_service: Any, goal_view: np.ndarray
) -> None:
    ros2 = [
        *ROS2_CAMERA,
        "--set",
        'camera.intrinsics="config"',  # pinned: every camera_info must agree with [camera]
    ]
    matches = hub.subscribe({hub.keys.matches: Matches}, depth=64)
    statuses = _statuses(hub)
    cam = start_service("ros2_camera", *ros2)
    feat = start_service("features", *ros2)
    g = graph(hub, 0)
    assert g["topics"]["/image_raw"]["subscriptions"] == ["/vservo_camera"], g
    assert g["topics"]["/camera_info"]["subscriptions"] == ["/vservo_camera"], g
    assert peer.wait_token("/MS/%/%/vservo_camera/%image_raw/")
    assert peer.wait_token("/MS/%/%/vservo_camera/%camera_info/")
    good = _image(goal_view)
    seen: list[Status] = []

    def status_with(**want: int) -> Status | None:
        gather(seen, statuses)
        for s in reversed(seen):
            if s.service == "ros2_camera":
                return s if all(s.counters.get(k, 0) == v for k, v in want.items()) else None
        return None

    peer.put(IMAGE_KEY, good)  # before any camera_info: held back, counted
    assert wait_for(lambda: status_with(images_held=1), 20.0), cam.output()
    peer.put(INFO_KEY, _info(fx=640.0))  # disagrees with [camera]: refused, and said why
    assert wait_for(lambda: status_with(camera_info_refused=1), 20.0), cam.output()
    assert "fx 640" in (status_with() or seen[-1]).notes["camera_info"]
    peer.put(IMAGE_KEY, good)
    assert wait_for(lambda: status_with(images_held=2), 20.0), cam.output()
    bad = {
        IMAGE_KEY: [
            b"\x00\x01\x00\x00\xff\xff",
            _image(goal_view, encoding="yuv422"),
            _image(goal_view)[:-100],
            _image(goal_view, height=100),
        ],
        INFO_KEY: [b"junk"],
        IMAGE_KEY.rsplit("/", 1)[0] + "/RIHS01_" + "0" * 64: [good],  # another definition
    }
    for key, payloads in bad.items():
        for payload in payloads:
            peer.put(key, payload)
    peer.put(IMAGE_KEY, good, attachment=None)  # rmw_zenoh's subscribers drop these too
    peer.put(INFO_KEY, _info())
    # Now the images go on, as a camera streams them. Images travel latest-wins (congestion
    # control DROP) from the bridge to the features service, so one frame alone may be lost
    # under load; the stream is what a real camera gives.
    sent = 0

    def send() -> None:
        nonlocal sent
        peer.put(IMAGE_KEY, good)
        sent += 1

    got: list[Matches] = resend_until_answered(send, matches, 60.0)
    assert got, cam.output() + feat.output()
    assert int(got[0].inlier.sum()) >= 20, got[0].inlier.sum()
    assert {m.seq for m in got} <= set(range(sent)), [m.seq for m in got]  # numbered from 0
    want = {"0/image_raw/*/*": 6, "0/camera_info/*/*": 1}

    def published_all() -> bool:
        s = status_with()
        return s is not None and s.counters.get("published") == sent and s.rejected == want

    assert wait_for(published_all, 20.0), seen[-1] if seen else None
    assert cam.proc.poll() is None and feat.proc.poll() is None


@pytest.mark.slow
def test_a_ros2_cameras_camera_info_gives_its_lens_and_a_changed_one_holds_the_images(
    hub: Bus, peer: Peer, start_service: Any, tmp_path: Path
) -> None:
    """camera.intrinsics = "camera_info" (a ROS 2 camera's default): K and the distortion
    are the first camera_info's, so that the features service undistorts a wide-angle
    camera's points (the matches' homography is the true one in ideal pixels); a
    camera_info that changes later is refused, counted and said, and images are held."""
    d = (-0.25, 0.05, 0.0, 0.0, 0.0)
    sc = Scenario("view").with_overrides(camera={"renderer": "tiny", "distortion": list(d)})
    pose = np.array([0.05, 0.0, 0.02])
    with Scene(sc) as scene:
        view = scene.render(pose)[0]
        goal = scene.render_goal()[1]
    goal_file = tmp_path / "goal.png"
    cv2.imwrite(str(goal_file), cv2.cvtColor(goal, cv2.COLOR_RGB2BGR))
    args = [*ROS2_CAMERA, "--set", f'features.reference_image="{goal_file}"']
    matches = hub.subscribe({hub.keys.matches: Matches}, depth=64)
    statuses = _statuses(hub)
    cam = start_service("ros2_camera", *args)
    feat = start_service("features", *args)
    assert peer.wait_token("/MS/%/%/vservo_camera/%camera_info/")
    peer.put(INFO_KEY, _info(d=d))
    got: list[Matches] = resend_until_answered(
        lambda: peer.put(IMAGE_KEY, _image(view)), matches, 60.0
    )
    assert got, cam.output() + feat.output()
    m = got[0]
    K = np.array([[600.0, 0.0, 319.5], [0.0, 600.0, 239.5], [0.0, 0.0, 1.0]])
    np.testing.assert_array_equal(m.camera_matrix, K)
    assert m.homography is not None and m.inlier.sum() >= 50
    corners = target_corners(sc.target)
    want = project(ground_to_camera(corners, pose), K)  # where a pinhole would see them
    got_corners = transfer(m.homography, project(corners, K))
    assert np.abs(got_corners - want).max() < 1.5, got_corners - want
    peer.put(INFO_KEY, _info(d=d, fx=640.0))  # another camera: refused, the images held
    seen: list[Status] = []

    def held() -> Status | None:
        peer.put(IMAGE_KEY, _image(view))
        gather(seen, statuses)
        cams = [s for s in seen if s.service == "ros2_camera"]
        if not cams or cams[-1].counters.get("camera_info_refused") != 1:
            return None
        return cams[-1] if cams[-1].counters.get("images_held", 0) >= 1 else None

    status = wait_for(held, 30.0)
    assert status, cam.output()
    assert "camera_info changed during the run" in status.notes["camera_info"]
    assert "fx 640" in status.notes["camera_info"] and "fx 600" in status.notes["camera_info"]


@pytest.mark.slow
def test_the_whole_loop_through_ros2_converges(tmp_path: Path, endpoint: str) -> None:
    """``vservo up --scenario ros2-loop``: the simulated robot speaks only ROS 2, and vservo
    servoes it through image_raw, camera_info and cmd_vel. A ROS 2 participant that joins
    the hub hears the servo state say paused (a real camera: ``vservo up`` waits to be told),
    resumes it on ``/vservo/enable`` (std_msgs/msg/Bool), then hears it say converged, the
    robot's odom at the goal, and a zero cmd_vel once the stack stops."""
    import signal
    import subprocess
    import sys

    from tests.conftest import REPO
    from vservo.deploy.status import query_status

    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "deploy.cli",
            "up",
            "--scenario",
            "ros2-loop",
            "--endpoint",
            endpoint,
            "--record",
            str(tmp_path / "loop.rrd"),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    lines: list[str] = []
    threading.Thread(target=lambda: lines.extend(up.stdout or []), daemon=True).start()
    odom_key = f"0/odom/nav_msgs::msg::dds_::Odometry_/{TS.hash_rihs01('nav_msgs/msg/Odometry')}"
    state_type = "diagnostic_msgs/msg/DiagnosticStatus"
    state_key = (
        f"0/servo_state/diagnostic_msgs::msg::dds_::DiagnosticStatus_/{TS.hash_rihs01(state_type)}"
    )
    peer = None
    try:
        assert wait_for(lambda: query_status("robot0", endpoint, timeout=1.0), 60.0, 0.5), lines
        peer = Peer(endpoint)
        for key in (odom_key, state_key, TWIST_KEY):
            peer.hear(key)

        def said(what: str) -> Any:
            return lambda samples: any(
                k == state_key and TS.deserialize_cdr(p, state_type).message.startswith(what)
                for k, p, _ in samples
            )

        assert peer.wait(said("paused"), 120.0), "".join(lines[-40:])
        assert set(twists([x for x in peer.samples if x[0] == TWIST_KEY])) <= {(0.0,) * 6}
        enable = TS.serialize_cdr(TS.types["std_msgs/msg/Bool"](data=True), "std_msgs/msg/Bool")
        bool_hash = TS.hash_rihs01("std_msgs/msg/Bool")
        peer.put(f"0/vservo/enable/std_msgs::msg::dds_::Bool_/{bool_hash}", bytes(enable))
        assert peer.wait(said("converged"), 240.0), "".join(lines[-40:])
        odom = [p for k, p, _ in peer.samples if k == odom_key][-1]
        pose = TS.deserialize_cdr(odom, "nav_msgs/msg/Odometry").pose.pose.position
        assert abs(pose.x) < 0.01 and abs(pose.y) < 0.01, (pose.x, pose.y)  # at the goal
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=60) == 130, "".join(lines[-40:])  # stopped by Ctrl-C
        moves = [k for k, _, _ in peer.samples if k == TWIST_KEY]
        assert len(moves) > 10
        last = [s for s in peer.samples if s[0] == TWIST_KEY][-1:]
        assert twists(last) == [(0.0,) * 6]
        # The recording has the goal image (served by features from its file) and replays
        # through vservo's own services, with nothing of ROS 2.
        from vservo.deploy.replay import _scenario_file
        from vservo.shared.config import load_scenario as load_file
        from vservo.shared.recording import read_run

        run = read_run(tmp_path / "loop.rrd")
        assert run.reference is not None and run.scenario_toml is not None
        replayed = load_file(_scenario_file(run, "realtime", [], tmp_path))
        assert replayed.camera.source == "sim" and not replayed.ros2.enabled
    finally:
        if peer is not None:
            peer.close()
        if up.poll() is None:
            up.kill()
            up.wait()


def test_the_packaged_goal_image_is_the_simulators_view_of_the_goal() -> None:
    from vservo.deploy.catalogue import load_scenario

    sc = load_scenario("ros2-loop")
    with Scene(sc) as scene:
        fresh, _ = scene.render(np.zeros(3))
    bgr = cv2.imread(str(sc.resolve(sc.features.reference_image)))
    assert bgr is not None
    packaged = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(packaged, fresh)


@pytest.mark.slow
def test_the_simulated_ros2_robot_refuses_bad_cmd_vel_and_follows_a_good_one(
    hub: Bus, peer: Peer, start_service: Any
) -> None:
    odom_key = "0/odom/nav_msgs::msg::dds_::Odometry_/" + TS.hash_rihs01("nav_msgs/msg/Odometry")
    peer.hear(odom_key)
    statuses = _statuses(hub)
    robot = start_service("ros2_robot", scenario="ros2-loop")
    g = graph(hub, 0)
    assert g["topics"]["/cmd_vel"]["subscriptions"] == ["/sim_robot"], g
    assert g["topics"]["/image_raw"]["publishers"] == ["/sim_robot"], g
    assert peer.wait_token("/MS/%/%/sim_robot/%cmd_vel/")
    cls = TS.types

    def twist(vx: float, wz: float = 0.0) -> bytes:
        v3 = cls["geometry_msgs/msg/Vector3"]
        msg = cls["geometry_msgs/msg/Twist"](
            linear=v3(x=vx, y=0.0, z=0.0), angular=v3(x=0.0, y=0.0, z=wz)
        )
        return bytes(TS.serialize_cdr(msg, "geometry_msgs/msg/Twist"))

    header = cls["std_msgs/msg/Header"](
        stamp=cls["builtin_interfaces/msg/Time"](sec=0, nanosec=0), frame_id="b"
    )
    inner = TS.deserialize_cdr(twist(1.0), "geometry_msgs/msg/Twist")
    stamped = cls["geometry_msgs/msg/TwistStamped"](header=header, twist=inner)
    wrong_type = bytes(TS.serialize_cdr(stamped, "geometry_msgs/msg/TwistStamped"))
    stamped_key = "0/cmd_vel/geometry_msgs::msg::dds_::TwistStamped_/" + TS.hash_rihs01(
        "geometry_msgs/msg/TwistStamped"
    )
    bad = [
        (TWIST_KEY, b"\x00\x01\x00\x00\x01"),
        (TWIST_KEY, twist(1.0)[:-8]),
        (TWIST_KEY, twist(float("nan"))),
        (stamped_key, wrong_type),
        (TWIST_KEY.rsplit("/", 1)[0] + "/RIHS01_" + "1" * 64, twist(1.0)),
    ]
    for key, payload in bad:
        peer.put(key, payload)
    peer.put(TWIST_KEY, twist(1.0), attachment=None)
    want = {"0/cmd_vel/*/*": len(bad) + 1}
    seen: list[Status] = []

    def counted() -> bool:
        gather(seen, statuses)
        return any(s.service == "ros2_robot" and s.rejected == want for s in seen)

    assert wait_for(counted, 20.0), (seen[-1].rejected if seen else None, robot.output())

    def forward(samples: list[tuple[str, bytes, bytes | None]]) -> bool:
        odom = [p for k, p, _ in samples if k == odom_key]
        return (
            bool(odom)
            and TS.deserialize_cdr(odom[-1], "nav_msgs/msg/Odometry").pose.pose.position.x > 0.14
        )

    peer.put(TWIST_KEY, twist(0.2))  # start 13 cm ahead of the goal: drive on, forward
    assert peer.wait(forward, 20.0), robot.output()
    assert robot.proc.poll() is None


@pytest.mark.slow
def test_ros2_capture_saves_a_ros2_cameras_image_and_prints_its_intrinsics(
    hub: Bus, endpoint: str, tmp_path: Path, goal_view: np.ndarray
) -> None:
    """``vservo ros2 capture``: the goal image of a ROS 2 camera, taken without ROS. An image
    it cannot read is passed over; the next good one is written as it was sent (bgr8 with
    padded rows in, the same pixels out), with the [camera] block of its camera_info."""
    import subprocess
    import sys

    from tests.conftest import REPO

    out = tmp_path / "goal.png"
    cli = [sys.executable, "-m", "vservo.deploy.cli", "ros2", "capture", str(out)]
    proc = subprocess.Popen(
        [*cli, "--router", endpoint, "--timeout", "120"],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        text=True,
    )
    peer = Peer(endpoint)
    try:
        assert peer.wait_token("/MS/%/%/vservo_capture/%image_raw/")
        assert peer.wait_token("/MS/%/%/vservo_capture/%camera_info/")
        peer.put(IMAGE_KEY, _image(goal_view, encoding="yuv422"))
        peer.put(INFO_KEY, _info(fx=612.5, model="rational_polynomial", d=(-0.3, 0.1) + (0.0,) * 6))
        peer.put(IMAGE_KEY, _image(goal_view, pad=4))
        text, _ = proc.communicate(timeout=120)
    finally:
        peer.close()
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, text
    bgr = cv2.imread(str(out))
    assert bgr is not None, text
    np.testing.assert_array_equal(cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB), goal_view)
    assert "width = 640\nheight = 480\nfx = 612.500" in text, text
    assert 'distortion_model = "rational_polynomial"\ndistortion = [-0.3, 0.1, 0, 0' in text, text
