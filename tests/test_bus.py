"""The bus's pieces that need no network: inbox bounds (depth, bytes, what is counted) and
Zenoh profile files (substitutions, errors)."""

from __future__ import annotations

import json
import threading
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import PINHOLE
from vservo.deploy.supervisor import profile_files
from vservo.shared.bus import BusConfig, BusError, Inbox, load_zenoh_file
from vservo.shared.config import ConfigError
from vservo.shared.messages import Image, Message, State


def _put(inbox: Inbox[Any], key: str, cls: type[Message], payload: bytes) -> None:
    """What a subscription on ``key`` does with a sample: decode it as ``cls`` and queue it."""
    inbox._deliver(key, lambda _k, p, _a: cls.decode(p), key, payload, None)


def _state(k: int) -> bytes:
    return State(seq=k, stamp=0.1 * k, pose=np.zeros(3), twist=np.zeros(3)).encode()


def _image(k: int, side: int = 64) -> bytes:
    px = np.zeros((side, side, 3), np.uint8)
    return Image(seq=k, stamp=0.1 * k, pose=np.zeros(3), pixels=px, **PINHOLE).encode()


def test_a_depth_one_inbox_keeps_the_latest_and_counts_the_rest() -> None:
    inbox: Inbox[State] = Inbox(depth=1)
    for k in range(5):
        _put(inbox, "s", State, _state(k))
    assert inbox.queued() == 1 and inbox.overflow_total() == 4
    msg = inbox.get(0.0)
    assert msg is not None and msg.seq == 4 and inbox.get(0.0) is None


def test_a_byte_bound_drops_the_oldest_under_their_own_key() -> None:
    size = len(_image(0))
    inbox: Inbox[Image | State] = Inbox(depth=100, max_bytes=3 * size)
    _put(inbox, "s", State, _state(0))
    for k in range(1, 6):
        _put(inbox, "img", Image, _image(k))
    kept = inbox.drain()
    assert [m.seq for m in kept] == [3, 4, 5]  # three images fit; the state went first
    assert inbox.overflow == {"s": 1, "img": 2}
    # One message larger than the bound is still delivered, alone.
    small: Inbox[Image] = Inbox(depth=10, max_bytes=10)
    _put(small, "img", Image, _image(1))
    _put(small, "img", Image, _image(2))
    assert [m.seq for m in small.drain()] == [2]


def test_malformed_payloads_are_counted_not_queued() -> None:
    inbox: Inbox[State] = Inbox(depth=4)
    _put(inbox, "s", State, b"\xc1")
    assert inbox.queued() == 0 and inbox.rejected_total() == {"s": 1}


def test_profile_files_substitute_folder_identity_and_secrets(tmp_path: Path) -> None:
    (tmp_path / "certs").mkdir()
    (tmp_path / "certs" / "camera.password").write_text('s3cr"et\n')
    f = tmp_path / "service.json5"
    f.write_text(
        '{ mode: "client", transport: { auth: { usrpwd: { user: "${NAME}",'
        ' password: "${FILE:certs/${NAME}.password}" } }, link: { tls: {'
        ' root_ca_certificate: "${DIR}/certs/ca.pem" } } } }'
    )
    conf = load_zenoh_file(f, "camera")
    assert json.loads(conf.get_json("transport/auth/usrpwd/user")) == "camera"
    assert json.loads(conf.get_json("transport/auth/usrpwd/password")) == 's3cr"et'
    assert json.loads(conf.get_json("transport/link/tls/root_ca_certificate")) == str(
        tmp_path.resolve() / "certs" / "ca.pem"
    )
    assert BusConfig(config_file=str(f), name="camera").mode == "client"
    with pytest.raises(BusError, match="needs .*features.password"):
        load_zenoh_file(f, "features")
    bad = tmp_path / "bad.json5"
    bad.write_text("{ mode: ")
    with pytest.raises(BusError, match="bad.json5"):
        load_zenoh_file(bad, "camera")
    with pytest.raises(BusError, match="cannot read"):
        load_zenoh_file(tmp_path / "missing.json5", "camera")


def test_a_profile_folder_needs_both_files(tmp_path: Path) -> None:
    assert profile_files(None) == (None, None)
    (tmp_path / "hub.json5").write_text("{}")
    with pytest.raises(ConfigError, match="no service.json5"):
        profile_files(str(tmp_path))
    repo = Path(__file__).resolve().parents[1] / "deploy" / "zenoh"
    for name in ("multihost", "secure"):
        hub, service = profile_files(str(repo / name))
        assert hub and service


def test_iterating_an_inbox_waits_for_each_message_and_ends_when_it_is_closed() -> None:
    """``for msg in inbox`` is how loops read; closing the inbox (a stopping service) ends
    the iteration at once, also while it waits, and later messages stay for ``drain``."""
    import threading

    inbox: Inbox[State] = Inbox(depth=8)
    seen: list[int] = []
    waiting = threading.Event()

    def read() -> None:
        for msg in inbox:
            seen.append(msg.seq)
            if msg.seq == 2:
                waiting.set()

    reader = threading.Thread(target=read)
    reader.start()
    for k in range(3):
        _put(inbox, "s", State, _state(k))
    assert waiting.wait(10.0)
    inbox.close()
    reader.join(10.0)
    assert not reader.is_alive() and seen == [0, 1, 2]
    _put(inbox, "s", State, _state(3))
    assert inbox.get(None) is None and [m.seq for m in inbox.drain()] == [3]


def test_a_runs_end_takes_what_is_queued_and_waits_for_its_last_frame() -> None:
    from vservo.deploy.runner import _until_seq

    inbox: Inbox[State] = Inbox(depth=16)
    for k in (1, 2):
        _put(inbox, "s", State, _state(k))
    sender = threading.Thread(target=_put, args=(inbox, "s", State, _state(3)))

    class LateThird:  # frame 3 is sent as the first two are taken: it comes during the wait
        def drain(self) -> list[State]:
            got = inbox.drain()
            sender.start()
            return got

        def get(self, timeout: float) -> State | None:
            return inbox.get(timeout)

    assert [m.seq for m in _until_seq(LateThird(), 3, 30.0)] == [1, 2, 3]
    sender.join()
    # Already there: nothing to wait for. Never coming: the bound, or the inbox's closing,
    # ends the wait.
    _put(inbox, "s", State, _state(4))
    assert [m.seq for m in _until_seq(inbox, 3, 30.0)] == [4]
    assert _until_seq(inbox, 9, 0.05) == []
    inbox.close()
    assert _until_seq(inbox, 9, 30.0) == []
