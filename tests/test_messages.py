"""Message round trips, and every kind of malformed payload rejected with MessageError."""

from __future__ import annotations

from typing import Any

import msgpack
import numpy as np
import pytest

from tests.conftest import K
from vservo.shared.messages import (
    Command,
    Image,
    Matches,
    Message,
    MessageError,
    ServoError,
    State,
    Status,
)


def samples() -> list[Message]:
    rng = np.random.default_rng(5)
    n = 7
    return [
        State(
            seq=3, stamp=0.3, pose=np.array([0.1, -0.2, 0.05]), twist=np.zeros(3), mode="realtime"
        ),
        Image(
            seq=4,
            stamp=0.4,
            pose=np.zeros(3),
            pixels=rng.integers(0, 255, (48, 64, 3), dtype=np.uint8),
            camera_matrix=K,
            distortion=np.array([-0.25, 0.1, 0.001, -0.002, 0.0]),
            distortion_model="plumb_bob",
            render_ms=12.5,
        ),
        Matches(
            seq=5,
            stamp=0.5,
            desired_xy=rng.uniform(0, 640, (n, 2)).astype(np.float32),
            current_xy=rng.uniform(0, 640, (n, 2)).astype(np.float32),
            score=np.linspace(0.1, 0.7, n, dtype=np.float32),
            inlier=np.array([True, False] * 3 + [True]),
            homography=np.eye(3),
            keypoints_xy=np.zeros((11, 2), np.float32),
            camera_matrix=K,
            width=640,
            height=480,
            n_reference=900,
            detector="sift",
            estimator="opencv-prosac",
            timings_ms={"detect": 40.0},
        ),
        Matches(
            seq=6,
            stamp=0.6,
            desired_xy=np.zeros((0, 2), np.float32),
            current_xy=np.zeros((0, 2), np.float32),
            score=np.zeros(0, np.float32),
            inlier=np.zeros(0, bool),
            homography=None,
            keypoints_xy=np.zeros((0, 2), np.float32),
            camera_matrix=K,
            width=64,
            height=48,
        ),
        ServoError(
            seq=7,
            stamp=0.7,
            error=np.arange(6.0),
            error_norm=7.4,
            mean_px=3.0,
            n_features=3,
            converged=False,
            status="ok",
            gain=1.0,
            control_ms=0.5,
        ),
        Command(seq=8, stamp=0.8, model="planar3", values=np.array([0.1, 0.0, -0.2])),
        Command(seq=9, stamp=0.9, model="unicycle", values=np.array([0.1, 0.3])),
        Status(
            seq=10,
            stamp=1.0,
            service="camera",
            pid=42,
            state="ready",
            counters={"published": 3},
            rejected={"vservo/r/sim/state": 1},
        ),
        State(
            seq=11,
            stamp=1.1,
            pose=np.array([0.1, -0.2, 0.05, 0.01, 0.02, 0.3]),
            twist=np.arange(6.0),
            mode="lockstep",
            joints=np.linspace(-1, 1, 7),
            joint_velocities=np.zeros(7),
            links=np.arange(30.0).reshape(10, 3) / 30,
        ),
        Command(seq=12, stamp=1.2, model="camera6", values=np.arange(6.0) / 10),
    ]


def _equal(a: Message, b: Message) -> None:
    assert type(a) is type(b)
    for key, value in vars(a).items():
        other = vars(b)[key]
        if isinstance(value, np.ndarray):
            assert value.dtype == other.dtype and np.array_equal(value, other), key
        else:
            assert value == other, key


@pytest.mark.parametrize("msg", samples(), ids=lambda m: f"{type(m).__name__}-{m.seq}")
def test_round_trip(msg: Message) -> None:
    _equal(type(msg).decode(msg.encode()), msg)


def _body(msg: Message) -> dict:
    return msgpack.unpackb(msg.encode(), raw=False)


def _pack(body: Any) -> bytes:
    return msgpack.packb(body, use_bin_type=True)


def _state_body() -> dict:
    return _body(samples()[0])


@pytest.mark.parametrize(
    ("mutate", "expected"),
    [
        (lambda b: b.update(v=2), "unsupported version 2"),
        (lambda b: b.pop("v"), "unsupported version None"),
        (lambda b: b.update(schema="vservo.image"), "schema is 'vservo.image'"),
        (lambda b: b.pop("pose"), "pose: missing"),
        (lambda b: b.update(seq="3"), "seq: expected an integer"),
        (lambda b: b.update(seq=-1), "seq: -1 is negative"),
        (lambda b: b.update(stamp=float("nan")), "stamp: nan is not finite"),
        (lambda b: b.update(mode="warp"), "mode: 'warp' is not one of"),
        (lambda b: b["pose"].update(shape=[4], data=np.zeros(4).tobytes()), "must both be"),
        (lambda b: b["pose"].update(shape=[3, 1]), "pose: shape [3, 1], expected 1 dimensions"),
        (lambda b: b.update(joints=_body(samples()[0])["pose"]), "joints and joint velocities"),
        (lambda b: b.update(links=_body(samples()[-2])["links"]), "links are an arm's"),
        (lambda b: b["pose"].update(dtype="float32"), "pose: dtype 'float32'"),
        (lambda b: b["pose"].update(data=b"\0" * 5), "5 data bytes"),
        (lambda b: b["pose"].update(data=np.array([np.nan, 0, 0]).tobytes()), "NaN or Inf"),
        (lambda b: b["twist"].update(data=np.array([np.inf, 0, 0]).tobytes()), "NaN or Inf"),
        (lambda b: b.update(pose=[0.0, 0.0, 0.0]), "expected an array map"),
        (lambda b: b["pose"].update(shape=[-3]), "not a list of sizes"),
    ],
)
def test_malformed_state_is_rejected(mutate, expected: str) -> None:
    body = _state_body()
    mutate(body)
    with pytest.raises(MessageError, match=expected.replace("[", r"\[").replace("]", r"\]")):
        State.decode(_pack(body))


def test_cross_field_checks() -> None:
    body = _body(samples()[2])
    body["score"] = _body(samples()[3])["score"]
    with pytest.raises(MessageError, match="score: 0 rows, desired_xy has 7"):
        Matches.decode(_pack(body))
    body = _body(samples()[5])
    body["model"] = "unicycle"
    with pytest.raises(MessageError, match="unicycle takes 2 values, got 3"):
        Command.decode(_pack(body))
    body = _body(samples()[1])
    body["pixels"] = {"dtype": "uint8", "shape": [2, 2, 3], "data": b"\0" * 12}
    with pytest.raises(MessageError, match="not a plausible image size"):
        Image.decode(_pack(body))


@pytest.mark.parametrize(
    "payload",
    [
        b"",
        b"\xc1",
        b"\x92\x01",
        _pack([1, 2, 3]),
        _pack("state"),
        _pack({1: 2}),
        samples()[0].encode()[:-3],
        b"\xdf\xff\xff\xff\xff",
    ],
    ids=[
        "empty",
        "reserved",
        "truncated-array",
        "list",
        "string",
        "int-keys",
        "truncated-message",
        "huge-map-header",
    ],
)
def test_garbage_is_rejected(payload: bytes) -> None:
    with pytest.raises(MessageError):
        State.decode(payload)


def test_seeded_fuzz_raises_only_message_errors() -> None:
    """Random bytes and random mutations of valid payloads: MessageError or a valid message,
    never another exception."""
    rng = np.random.default_rng(2024)
    valid = [m.encode() for m in samples()]
    types = [type(m) for m in samples()]
    for i in range(3000):
        kind = types[i % len(types)]
        if i % 3 == 0:
            payload = rng.bytes(int(rng.integers(0, 200)))
        else:
            base = bytearray(valid[int(rng.integers(len(valid)))])
            for _ in range(int(rng.integers(1, 6))):
                base[int(rng.integers(len(base)))] = int(rng.integers(256))
            if i % 3 == 2:
                base = base[: int(rng.integers(len(base)))]
            payload = bytes(base)
        try:
            msg = kind.decode(payload)
        except MessageError:
            continue
        assert isinstance(msg, kind)
        for value in vars(msg).values():
            if isinstance(value, np.ndarray) and value.dtype.kind == "f":
                assert np.all(np.isfinite(value))


def test_oversized_payload_is_rejected_before_parsing() -> None:
    with pytest.raises(MessageError, match="too large"):
        Image.decode(b"\0" * (64 * 1024 * 1024 + 1))


def test_every_message_field_has_a_decoder_whatever_its_annotation_spelling() -> None:
    """Field kinds come from the resolved type hints, not the annotation's text: an
    annotation spelled another way decodes the same, and a type nobody can decode is an
    error when the class is first used, not a silently wrong field."""
    import dataclasses
    import typing

    from vservo.shared import messages

    for cls in (c for c in vars(messages).values() if isinstance(c, type)):
        if issubclass(cls, messages.Message) and cls is not messages.Message:
            assert set(messages._field_kinds(cls)) == {f.name for f in dataclasses.fields(cls)}
    assert messages._kind(typing.Optional[np.ndarray]) == "array"  # noqa: UP045
    assert messages._kind(dict[str, float]) == ("map", float)
    with pytest.raises(TypeError, match="no decoder"):
        messages._kind(list[int])
