"""The ROS 2 wire format, against the golden values of rmw_zenoh's design document and
REP-2016, and against independent implementations: rosbags' typestore for hashes and
definitions, mcap-ros2-support's own CDR encoder and decoder for payloads."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import numpy as np
import pytest
from mcap.records import Schema
from mcap_ros2._dynamic import serialize_dynamic
from mcap_ros2.decoder import DecoderFactory
from rosbags.typesys import Stores, get_typestore

from vservo.shared.config import CameraConfig, ConfigError, Scenario, load_stack
from vservo.shared.config.ros2 import OPTICAL_RPY, Ros2Config
from vservo.shared.geometry.frames import Frame, rotation_rpy
from vservo.shared.geometry.lens import Lens
from vservo.shared.keys import Ros2Names
from vservo.shared.messages import ServoError
from vservo.shared.ros2 import convert
from vservo.shared.ros2.odometry import OdometryCheck
from vservo.shared.ros2.wire import (
    CAMERA_INFO,
    DIAGNOSTIC,
    FLOAT64_ARRAY,
    IMAGE,
    ODOMETRY,
    POSE_STAMPED,
    SENSOR_QOS,
    TWIST,
    TWIST_STAMPED,
    Attachment,
    QoS,
    Ros2Error,
    RosType,
    check_key,
    gid_of,
)

STRING = RosType("std_msgs/msg/String")
TWIST_HASH = "RIHS01_9c45bf16fe0983d80e3cfe750d6835843d265a9a6c46bd2e609fcddde6fb8d2a"
IMAGE_HASH = "RIHS01_d31d41a9a4c4bc8eae9be757b0beed306564f7526c88ea6a4588fb9582527d47"
STRING_HASH = "RIHS01_df668c740482bbd48fb39d76a70dfd4bd59db1288021743503259e948f6b1a18"


def test_type_hashes_and_key_expressions_are_the_golden_ones() -> None:
    assert TWIST.hash == TWIST_HASH
    assert IMAGE.hash == IMAGE_HASH
    assert STRING.hash == STRING_HASH
    assert TWIST.dds == "geometry_msgs::msg::dds_::Twist_"
    root = Ros2Names(0, "", "vservo", "z")
    assert root.topic("cmd_vel", TWIST.dds, TWIST.hash) == (
        "0/cmd_vel/geometry_msgs::msg::dds_::Twist_/" + TWIST_HASH
    )
    # docs/design.md: chatter under the namespace /robot1; an absolute name ignores it.
    robot1 = Ros2Names(0, "/robot1", "talker", "z")
    assert robot1.topic("chatter", STRING.dds, STRING.hash) == (
        "0/robot1/chatter/std_msgs::msg::dds_::String_/" + STRING_HASH
    )
    assert robot1.topic("/chatter", STRING.dds, STRING.hash).startswith("0/chatter/")
    assert robot1.topic_any_type("camera/image_raw") == "0/robot1/camera/image_raw/*/*"


def test_liveliness_tokens_are_the_design_documents_examples() -> None:
    listener = Ros2Names(2, "", "listener", "aac3178e146ba6f1fc6e6a4085e77f21")
    assert (
        listener.node_token(0) == "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/0/NN/%/%/listener"
    )
    assert listener.entity_token(
        0, 10, "MS", "chatter", STRING.dds, STRING.hash, QoS(depth=10).token
    ) == (
        "@ros2_lv/2/aac3178e146ba6f1fc6e6a4085e77f21/0/10/MS/%/%/listener/%chatter/"
        f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,10:,:,:,,"
    )
    talker = Ros2Names(2, "", "talker", "8b20917502ee955ac4476e0266340d5c")
    assert talker.entity_token(
        0, 10, "MP", "chatter", STRING.dds, STRING.hash, QoS(depth=7).token
    ) == (
        "@ros2_lv/2/8b20917502ee955ac4476e0266340d5c/0/10/MP/%/%/talker/%chatter/"
        f"std_msgs::msg::dds_::String_/{STRING_HASH}/::,7:,:,:,,"
    )
    ns = Ros2Names(0, "/robot1/base", "vservo", "ab")
    assert ns.node_token(0) == "@ros2_lv/0/ab/0/0/NN/%/%robot1%base/vservo"
    assert ns.entity_token(0, 1, "MP", "cmd_vel", "T", "H", QoS().token).split("/")[9] == (
        "%robot1%base%cmd_vel"
    )
    assert SENSOR_QOS.token == "2::,5:,:,:,,"
    assert QoS(depth=42).token == "::,:,:,:,,"  # rmw_zenoh's default depth is left out
    assert QoS(durability="transient_local", depth=1).token == ":1:,1:,:,:,,"


@pytest.mark.parametrize("bad", ["", "1abc", "a//b", "a b", "a/", "é"])
def test_bad_ros_names_are_refused(bad: str) -> None:
    with pytest.raises(ValueError):
        Ros2Names(0, "", "vservo").qualified(bad)
    with pytest.raises(ValueError):
        Ros2Names(0, "/" + bad if bad else "x", "vservo") if bad else Ros2Names(0, "x", "v")


def test_attachment_is_33_bytes_little_endian_and_checked() -> None:
    gid = gid_of("@ros2_lv/0/ab/0/1/MP/%/%/vservo/%cmd_vel/T/H/::,10:,:,:,,")
    assert len(gid) == 16 and gid == gid_of(
        "@ros2_lv/0/ab/0/1/MP/%/%/vservo/%cmd_vel/T/H/::,10:,:,:,,"
    )
    raw = Attachment(7, 1_700_000_000_123_456_789, gid).encode()
    assert len(raw) == 33
    assert raw[:8] == (7).to_bytes(8, "little")
    assert raw[8:16] == (1_700_000_000_123_456_789).to_bytes(8, "little")
    assert raw[16] == 16 and raw[17:] == gid
    assert Attachment.decode(raw) == Attachment(7, 1_700_000_000_123_456_789, gid)
    for bad in (None, raw[:-1], raw + b"\0", raw[:16] + b"\x08" + raw[17:]):
        with pytest.raises(Ros2Error):
            Attachment.decode(bad)


def test_a_key_of_another_type_or_definition_is_refused() -> None:
    check_key(f"0/cmd_vel/{TWIST.dds}/{TWIST.hash}", TWIST)
    with pytest.raises(Ros2Error, match="not a geometry_msgs"):
        check_key(f"0/cmd_vel/{TWIST_STAMPED.dds}/{TWIST_STAMPED.hash}", TWIST)
    with pytest.raises(Ros2Error, match="type hash"):
        check_key(f"0/cmd_vel/{TWIST.dds}/RIHS01_{'0' * 64}", TWIST)


def _examples() -> dict[RosType, object]:
    err = ServoError(
        seq=4,
        stamp=0.4,
        error=np.arange(6.0),
        error_norm=2.0,
        mean_px=1.25,
        n_features=3,
        converged=False,
        status="ok",
        gain=0.5,
    )
    rgb = np.random.default_rng(1).integers(0, 255, (12, 10, 3), dtype=np.uint8)
    return {
        TWIST: convert.twist_message(np.array([0.1, 0.2, 0.3]), np.array([0, 0, -0.4]), False, "b"),
        TWIST_STAMPED: convert.twist_message(np.ones(3), np.zeros(3), True, "base_link"),
        IMAGE: convert.image_message(rgb, "camera", 123),
        CAMERA_INFO: convert.camera_info_message(Lens.of_config(CameraConfig()), "camera", 5),
        ODOMETRY: convert.odometry_message(
            np.array([0.1, 0.5, 0.2]), np.ones(3), np.zeros(3), "odom", "base_link"
        ),
        POSE_STAMPED: convert.pose_message(np.array([0.1, 0.5, 0.2]), "goal", 9),
        DIAGNOSTIC: convert.servo_state_message(err, "vservo"),
        FLOAT64_ARRAY: convert.feature_error_message(err),
    }


@pytest.mark.parametrize("ros_type", list(_examples()), ids=lambda t: t.name)
def test_cdr_round_trips_and_an_independent_decoder_agrees(ros_type: RosType) -> None:
    msg = _examples()[ros_type]
    payload = ros_type.serialize(msg)
    assert payload[:4] == b"\x00\x01\x00\x00"  # CDR little-endian
    again = ros_type.deserialize(payload)
    assert ros_type.serialize(again) == payload
    # mcap-ros2-support parses the definition rosbags generated and decodes the bytes itself.
    decode = DecoderFactory().decoder_for("cdr", _schema(ros_type))
    assert decode is not None
    other = decode(payload)
    if ros_type is TWIST:
        assert (other.linear.x, other.linear.y, other.angular.z) == (0.1, 0.2, -0.4)
    if ros_type is IMAGE:
        assert bytes(other.data) == bytes(np.asarray(msg.data))  # type: ignore[attr-defined]
        assert (other.height, other.width, other.step, other.encoding) == (12, 10, 30, "rgb8")
    if ros_type is DIAGNOSTIC:
        assert {kv.key: kv.value for kv in other.values}["mean_error_px"] == "1.2500"
    # … and its encoder writes what ours reads.
    encode = serialize_dynamic(ros_type.name, ros_type.msgdef)[ros_type.name]
    assert ros_type.serialize(ros_type.deserialize(encode(_as_dict(other)))) == payload


def _schema(ros_type: RosType) -> Schema:
    return Schema(id=1, name=ros_type.name, encoding="ros2msg", data=ros_type.msgdef.encode())


def _as_dict(msg: object) -> object:
    if isinstance(msg, list | tuple):
        return [_as_dict(v) for v in msg]
    if hasattr(msg, "__slots__"):
        return {k: _as_dict(getattr(msg, k)) for k in msg.__slots__}
    if isinstance(msg, bytes | bytearray | memoryview):
        return bytes(msg)
    return msg


def test_malformed_cdr_raises_the_one_error_and_nothing_else() -> None:
    payload = IMAGE.serialize(_examples()[IMAGE])
    rng = np.random.default_rng(3)
    cases = [
        b"",
        b"\x00\x01",
        payload[:20],
        payload[:-1],
        payload + b"\0" * 8,
        b"\x00\x01\x00\x00" + b"\xff" * 40,
    ]
    cases += [
        bytes(rng.integers(0, 256, int(rng.integers(0, 200)), dtype=np.uint8)) for _ in range(200)
    ]
    for raw in cases:
        try:
            msg = IMAGE.deserialize(raw)
        except Ros2Error:
            continue
        convert_or_refuse(msg)  # what decodes must still pass the content checks or fail cleanly


def convert_or_refuse(msg: object) -> None:
    try:
        convert.image_pixels(msg)
    except Ros2Error:
        pass


def _image(encoding: str, rgb: np.ndarray, pad: int) -> object:
    h, w, _ = rgb.shape
    rows = {"rgb8": rgb, "bgr8": rgb[:, :, ::-1], "mono8": rgb[:, :, :1]}[encoding]
    c = rows.shape[2]
    data = np.zeros((h, w * c + pad), np.uint8)
    data[:, : w * c] = rows.reshape(h, w * c)
    data[:, w * c :] = 77  # padding that must not leak into the image
    return IMAGE.cls()(
        header=convert.header("cam"),
        height=h,
        width=w,
        encoding=encoding,
        is_bigendian=0,
        step=w * c + pad,
        data=data.reshape(-1),
    )


@pytest.mark.parametrize("encoding", ["rgb8", "bgr8", "mono8"])
@pytest.mark.parametrize("pad", [0, 3, 64])
def test_images_of_every_encoding_and_any_step_padding_come_out_rgb(
    encoding: str, pad: int
) -> None:
    rgb = np.random.default_rng(2).integers(0, 255, (17, 23, 3), dtype=np.uint8)
    if encoding == "mono8":
        rgb = np.repeat(rgb[:, :, :1], 3, axis=2)
    msg = IMAGE.deserialize(IMAGE.serialize(_image(encoding, rgb, pad)))
    np.testing.assert_array_equal(convert.image_pixels(msg), rgb)


def test_images_that_disagree_with_their_fields_are_refused() -> None:
    rgb = np.zeros((16, 16, 3), np.uint8)
    good = _image("rgb8", rgb, 0)
    for change, why in (
        ({"encoding": "yuv422"}, "encoding"),
        ({"encoding": "16UC1"}, "encoding"),
        ({"step": 15}, "shorter than a row"),
        ({"height": 17}, "fields say"),
        ({"width": 4, "step": 12, "height": 64}, "plausible"),
    ):
        msg = dataclasses.replace(good, **change)  # type: ignore[type-var]
        with pytest.raises(Ros2Error, match=why):
            convert.image_pixels(msg)


def test_camera_info_must_agree_with_the_scenarios_camera_when_it_is_pinned() -> None:
    lens = Lens.of_config(CameraConfig())
    gate = convert.CameraInfoGate(lens)
    info = convert.camera_info_message(lens, "c")
    assert gate.offer(convert.lens_of_camera_info(info)) is None and gate.accepted
    other = Lens.of_config(CameraConfig(fx=640.0, fy=640.0))
    why = gate.offer(convert.lens_of_camera_info(convert.camera_info_message(other, "c")))
    assert why is not None and "fx 640" in why and "fy 640" in why and not gate.accepted
    distorted = Lens.of_config(CameraConfig(distortion=(-0.2, 0.0, 0.0, 0.0, 0.0)))
    why = gate.offer(convert.lens_of_camera_info(convert.camera_info_message(distorted, "c")))
    assert why is not None and "distortion plumb_bob [-0.2" in why
    assert gate.offer(convert.lens_of_camera_info(info)) is None and gate.lens == lens


def test_twists_change_frame_as_rigid_bodies_do() -> None:
    optical = Frame.from_xyz_rpy((0.0, 0.0, 0.0), OPTICAL_RPY)
    np.testing.assert_allclose(optical.rotation, [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-12)
    # planar3 (vx right, vz forward, ωy turning right) → base (x forward, y left, z up)
    lin, ang = convert.base_twist("planar3", np.array([0.1, 0.2, 0.3]), optical)
    np.testing.assert_allclose(lin, [0.2, -0.1, 0.0], atol=1e-12)
    np.testing.assert_allclose(ang, [0.0, 0.0, -0.3], atol=1e-12)
    lin, ang = convert.base_twist("unicycle", np.array([0.2, 0.5]), optical)
    np.testing.assert_allclose([*lin, *ang], [0.2, 0, 0, 0, 0, -0.5])
    # A camera 0.3 m ahead of the base turning on the spot: the base moves sideways.
    ahead = Frame.from_xyz_rpy((0.3, 0.0, 0.4), OPTICAL_RPY)
    # A camera 0.3 m ahead of the base, turning right on the spot: the base swings left,
    # ω × (base − camera) = (−0.5 ẑ) × (−0.3 x̂ − 0.4 ẑ) = +0.15 ŷ.
    lin, ang = convert.base_twist("planar3", np.array([0.0, 0.0, 0.5]), ahead)
    np.testing.assert_allclose(lin, [0.0, 0.15, 0.0], atol=1e-12)
    rng = np.random.default_rng(4)
    for _ in range(20):
        f = Frame(rotation_rpy(*rng.uniform(-3, 3, 3)), rng.uniform(-1, 1, 3))
        v, w = rng.normal(size=3), rng.normal(size=3)
        v2, w2 = f.twist_from_parent(*f.twist_to_parent(v, w))
        np.testing.assert_allclose(np.r_[v2, w2], np.r_[v, w], atol=1e-12)
        # the velocity of a body point q (child coordinates), both ways
        q = rng.normal(size=3)
        vp, wp = f.twist_to_parent(v, w)
        np.testing.assert_allclose(
            f.rotation @ (v + np.cross(w, q)),
            vp + np.cross(wp, f.rotation @ q + f.translation),
            atol=1e-12,
        )
    for model, values in (
        ("planar3", np.array([0.1, -0.2, 0.3])),
        ("unicycle", np.array([0.2, -0.1])),
    ):
        back = convert.command_values(model, *convert.base_twist(model, values, ahead), ahead)
        np.testing.assert_allclose(back, values, atol=1e-12)
    # An arm's camera twist: unchanged in the camera's own frame (MoveIt Servo's
    # delta_twist_cmds in the camera link), and moved as a rigid body's to another frame.
    v6 = np.array([0.01, -0.02, 0.03, 0.1, -0.2, 0.3])
    same = Frame.from_xyz_rpy((0.0, 0.0, 0.0), (0.0, 0.0, 0.0))
    np.testing.assert_array_equal(np.r_[convert.base_twist("camera6", v6, same)], v6)
    lin, ang = convert.base_twist("camera6", v6, ahead)
    np.testing.assert_allclose(np.r_[ahead.twist_from_parent(lin, ang)], v6, atol=1e-12)


def test_poses_go_out_in_rep103_axes_and_come_back() -> None:
    pose = np.array([0.1, -0.3, 0.25])  # 10 cm right, 30 cm behind, turned right
    msg = convert.pose_message(pose, "goal")
    assert (msg.pose.position.x, msg.pose.position.y) == (-0.3, -0.1)
    assert math.isclose(2 * math.atan2(msg.pose.orientation.z, msg.pose.orientation.w), -0.25)
    np.testing.assert_allclose(convert.planar_pose_of(msg), pose, atol=1e-12)


def test_scenario_rules_for_a_ros2_camera_and_the_stack_it_runs() -> None:
    with pytest.raises(ConfigError, match="ros2.enabled"):
        Scenario("x").with_overrides(camera={"source": "ros2"})
    holonomic = {"model": "planar3", "holonomic": True}
    sc = Scenario("x").with_overrides(
        robot=holonomic,
        ros2={"enabled": True, "simulate_robot": True},
        camera={"source": "ros2"},
        run={"mode": "realtime"},
        features={"reference_image": "astronaut.png"},
    )
    assert sc.camera.from_camera_info and sc.starts_paused  # a real camera: its own K, paused
    stack = load_stack("deploy/stack.toml").for_scenario(sc)
    assert stack.stages == (
        ("recorder", "features", "controller", "ros2_camera", "ros2"),
        ("ros2_robot",),
    )
    mirrored = load_stack("deploy/stack.toml").for_scenario(
        Scenario("x").with_overrides(robot=holonomic, ros2={"enabled": True})
    )
    assert mirrored.order == ("recorder", "camera", "features", "controller", "ros2", "simulator")
    opencv = Scenario("x").with_overrides(
        camera={"source": "opencv", "device": "0"},
        run={"mode": "realtime"},
        features={"reference_image": "astronaut.png"},
    )
    assert load_stack("deploy/stack.toml").for_scenario(opencv).stages == (
        ("recorder", "features", "controller", "opencv_camera"),
    )


def test_a_ros2_robot_must_say_what_its_base_can_do_and_where_its_camera_is() -> None:
    """What users got wrong on a real robot is refused at load: a planar3 law (which sends
    linear.y) on a base not said to be holonomic, and a unicycle whose two camera positions
    (ahead of the axle for the law, in base_link for the bridge) disagree."""
    with pytest.raises(
        ConfigError, match=r"ros2.enabled: .*robot.model = 'planar3' commands the lateral.*unicycle"
    ):
        Scenario("x").with_overrides(ros2={"enabled": True})
    with pytest.raises(ConfigError, match=r"ros2.camera_xyz_m: puts the camera 0.2 m ahead.*0.1"):
        Scenario("x").with_overrides(
            robot={"model": "unicycle", "camera_offset_m": 0.1},
            ros2={"enabled": True, "camera_xyz_m": [0.2, 0.0, 0.3]},
        )
    agreed = Scenario("x").with_overrides(
        robot={"model": "unicycle", "camera_offset_m": 0.1},
        ros2={"enabled": True, "camera_xyz_m": [0.1, 0.0, 0.3]},
    )
    assert agreed.law == "unicycle"
    with pytest.raises(ConfigError, match="holonomic: only a planar3 robot is holonomic"):
        Scenario("x").with_overrides(robot={"model": "unicycle", "holonomic": True})
    with pytest.raises(ConfigError, match="intrinsics: 'camera_info' needs a ROS 2 camera"):
        Scenario("x").with_overrides(camera={"intrinsics": "camera_info"})
    with pytest.raises(ConfigError, match="device: is the OpenCV camera"):
        Scenario("x").with_overrides(camera={"source": "opencv"})
    with pytest.raises(ConfigError, match="distortion: plumb_bob takes 4 or 5 coefficients, got 3"):
        Scenario("x").with_overrides(camera={"distortion": [0.1, 0.0, 0.0]})
    with pytest.raises(ConfigError, match="distortion: equidistant takes 4 coefficients"):
        Scenario("x").with_overrides(
            camera={"distortion_model": "equidistant", "distortion": [0.1, 0, 0, 0, 0]}
        )

    with pytest.raises(ConfigError, match="namespace"):
        Scenario("x").with_overrides(ros2={"namespace": "no/leading/slash"})


def test_odometry_says_once_which_commanded_axis_the_base_ignores_or_inverts() -> None:
    """A differential base told to move sideways, whose turns are also wired backwards: the
    twist it reports in odom, against the one sent on cmd_vel."""
    check = OdometryCheck()
    found: list[str] = []
    for k in range(60):
        t = 0.1 * k
        check.commanded(t, np.array([0.1, 0.05, 0.0]), np.array([0.0, 0.0, 0.3]))
        found += check.measured(t, np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, -0.3]))
    assert len(found) == 2, found
    assert any("ignores linear.y" in f and "robot.model = 'unicycle'" in f for f in found)
    assert any("moves angular.z the other way" in f for f in found)
    quiet = OdometryCheck()  # a base that follows: nothing to say; small commands say nothing
    for k in range(60):
        quiet.commanded(0.1 * k, np.array([0.1, 0.001, 0.0]), np.array([0.0, 0.0, 0.3]))
        assert quiet.measured(0.1 * k, np.array([0.1, 0.0, 0.0]), np.array([0.0, 0.0, 0.3])) == []


def test_humble_keys_and_tokens_carry_no_type_hash_as_rmw_zenohs_humble_branch_writes() -> None:
    """rmw_zenoh's Humble design doc: ``<domain>/<name>/<type>/TypeHashNotSupported`` for data,
    and the same placeholder where a liveliness token carries the hash; the CDR is Humble's."""
    humble = TWIST.on("humble")
    assert humble.hash == "TypeHashNotSupported" and TWIST.hash.startswith("RIHS01_")
    names = Ros2Config(distro="humble", namespace="/robot1").names("aac3178e")
    assert names.topic("cmd_vel", humble.dds, humble.hash) == (
        "0/robot1/cmd_vel/geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported"
    )
    token = names.entity_token(0, 10, "MP", "cmd_vel", humble.dds, humble.hash, "::,10:,:,:,,")
    assert token == (
        "@ros2_lv/0/aac3178e/0/10/MP/%/%robot1/vservo/%robot1%cmd_vel/"
        "geometry_msgs::msg::dds_::Twist_/TypeHashNotSupported/::,10:,:,:,,"
    )
    msg = convert.twist_message(np.array([0.1, 0, 0]), np.array([0, 0, 0.2]), False, "base")
    humble_store: Any = get_typestore(Stores.ROS2_HUMBLE)
    back = humble_store.deserialize_cdr(humble.serialize(msg), "geometry_msgs/msg/Twist")
    assert (back.linear.x, back.angular.z) == (0.1, 0.2)
    with pytest.raises(Ros2Error, match="a ROS 2 jazzy node's: set ros2.distro = 'jazzy'"):
        check_key(f"0/cmd_vel/{TWIST.dds}/{TWIST.hash}", humble)
    with pytest.raises(Ros2Error, match="a ROS 2 humble node's: set ros2.distro = 'humble'"):
        check_key(f"0/cmd_vel/{TWIST.dds}/TypeHashNotSupported", TWIST)
    assert Ros2Config(node_name="vservo").names("z").qualified("~/enable") == "/vservo/enable"
