"""The secure profile (deploy/zenoh/secure): TLS with client certificates, user/password login
and access control on the hub. Credentials are made for the test by the profile's own
``make-certs.sh`` in a copy of the profile, so a developer's certificates are never touched.

- Without valid credentials — no certificate, a certificate of another CA, a wrong password —
  a session cannot join, and a peer that keeps trying receives nothing.
- With a valid login but another identity than the controller's, velocity commands do not
  reach the robot; the same forged commands under the controller's identity do (which shows
  that the identity, not the method, is what is refused).
"""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import REPO, free_port, gather, wait_for
from vservo.shared.bus import Bus, BusConfig, BusError
from vservo.shared.messages import Command, State

SECURE = REPO / "deploy" / "zenoh" / "secure"


def _make_profile(folder: Path) -> Path:
    folder.mkdir(parents=True)
    for name in ("hub.json5", "service.json5", "make-certs.sh"):
        shutil.copy2(SECURE / name, folder / name)
    r = subprocess.run(["sh", str(folder / "make-certs.sh")], capture_output=True, text=True)
    assert r.returncode == 0, r.stdout + r.stderr
    return folder


# Its tests share a costly module fixture: one worker runs them all (`make test`, xdist).
pytestmark = pytest.mark.xdist_group("test_security")


@pytest.fixture(scope="module")
def profile(tmp_path_factory: pytest.TempPathFactory) -> Path:
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed (the secure profile's credentials are made with it)")
    return _make_profile(tmp_path_factory.mktemp("secure") / "secure")


@pytest.fixture(scope="module")
def robot_host(profile: Path, tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    """A secure lockstep stack without features and controller: the simulator waits for
    commands that only a forger could send. Yields the hub's endpoint."""
    endpoint = f"tls/127.0.0.1:{free_port()}"
    rec = tmp_path_factory.mktemp("rec") / "secure.rrd"
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vservo.deploy.cli",
            "up",
            "--profile",
            str(profile),
            "--endpoint",
            endpoint,
            "--robot",
            "secure",
            "--stack",
            "deploy/stacks/robot-host.toml",
            "--record",
            str(rec),
            "--set",
            "run.resend_s=0.5",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    lines: list[str] = []
    threading.Thread(target=lines.extend, args=(up.stdout or [],), daemon=True).start()
    try:
        assert wait_for(lambda: any("up on" in line for line in lines), 120.0), "".join(lines)
        yield endpoint
    finally:
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=60) == 130, "".join(lines)  # stopped by Ctrl-C


def _client(profile: Path, endpoint: str, name: str, service_file: Path | None = None) -> Bus:
    file = service_file or profile / "service.json5"
    bus = Bus(BusConfig(robot="secure", connect=(endpoint,), config_file=str(file), name=name))
    bus.open()
    return bus


def _states_seen(bus: Bus, n: int, timeout: float = 30.0) -> list[State]:
    """The first ``n`` states this session receives (fewer if ``timeout`` passes first):
    the stack re-sends its state every 0.5 s while no command comes."""
    inbox = bus.subscribe({bus.keys.state: State}, depth=10_000)
    seen: list[State] = []
    wait_for(lambda: len(gather(seen, inbox)) >= n, timeout)
    return seen


@pytest.mark.slow
def test_without_valid_credentials_nothing_joins(
    profile: Path, robot_host: str, tmp_path: Path
) -> None:
    with _client(profile, robot_host, "operator") as ok:  # the control: a valid login sees data
        assert _states_seen(ok, 1)
    text = (profile / "service.json5").read_text()
    no_cert = tmp_path / "no-cert.json5"
    no_cert.write_text(
        "\n".join(
            line for line in text.splitlines() if "connect_" not in line and "mtls" not in line
        )
    )
    rogue = _make_profile(tmp_path / "rogue")  # certificates of another CA, same names
    wrong_password = tmp_path / "wrong.json5"
    wrong_password.write_text(text.replace("${FILE:certs/${NAME}.password}", "guessed"))
    (tmp_path / "certs").symlink_to(profile / "certs")  # the real certificates, wrong password
    attempts = {
        "no client certificate": (profile, no_cert),
        "a certificate of another CA": (rogue, rogue / "service.json5"),
        "a wrong password": (profile, wrong_password),
    }
    for what, (prof, file) in attempts.items():
        with pytest.raises(BusError):
            _client(prof, robot_host, "operator", file).close()
            pytest.fail(f"a session with {what} joined")
    # A peer that keeps retrying in the background instead of failing: it receives nothing.
    peer = tmp_path / "peer.json5"
    peer.write_text(no_cert.read_text().replace('mode: "client"', 'mode: "peer"'))
    with (
        Bus(BusConfig(robot="secure", connect=(robot_host,), config_file=str(peer))) as spy,
        _client(profile, robot_host, "operator") as ok,
    ):
        spied = spy.subscribe({spy.keys.state: State}, depth=10_000)
        assert len(_states_seen(ok, 6)) == 6  # 3 s of the stack's re-sent states…
        assert spied.drain() == []  # …and none of them reached the spy


def _forge(profile: Path, endpoint: str, identity: str, n: int) -> list[State]:
    """Publish, as ``identity``, a command for every state seen, until ``n`` states were
    seen (a refused command leaves the robot re-sending its state every 0.5 s); return them."""
    with _client(profile, endpoint, identity) as bus:
        states = bus.subscribe({bus.keys.state: State}, depth=10_000)
        pub = bus.publisher(bus.keys.command)
        seen: list[State] = []
        end = time.monotonic() + 60.0  # a bound only: n states come within a few seconds
        while len(seen) < n and time.monotonic() < end:
            st = states.get(0.1)
            if st is None:
                continue
            seen.append(st)
            pub.put(
                Command(
                    seq=st.seq, stamp=st.stamp, model="planar3", values=np.array([0.1, 0.0, 0.0])
                )
            )
        return seen


@pytest.mark.slow
def test_only_the_controller_identity_moves_the_robot(profile: Path, robot_host: str) -> None:
    for identity in ("operator", "camera", "simulator"):
        seen = _forge(profile, robot_host, identity, 6)
        assert seen, f"{identity} saw no state (the stack should be live)"
        assert len({s.seq for s in seen}) == 1, (
            f"{identity} moved the robot: {[s.seq for s in seen]}"
        )
    seen = _forge(profile, robot_host, "controller", 6)
    assert len({s.seq for s in seen}) >= 3, [s.seq for s in seen]
    assert seen[-1].pose[0] > seen[0].pose[0]  # it did drive sideways


def _heard(profile: Path, endpoint: str, forger: str, key: str, listener: str) -> list[str]:
    """What ``listener`` hears on ``key`` when ``forger`` puts a sample there and then a
    status — allowed for everyone, on the same link, so it comes after the sample if the
    sample passed the hub."""
    heard: list[str] = []
    with _client(profile, endpoint, listener) as robot:
        got = robot.subscribe_raw({key: lambda k, p, a: "heard"}, depth=100)
        marks = robot.subscribe_raw({robot.keys.status(forger): lambda k, p, a: "mark"}, depth=100)
        with _client(profile, endpoint, forger) as bus:
            bus.publisher(key).put_bytes(b"\x00\x01\x00\x00" + bytes(48), bytes(33))
            status = bus.publisher(bus.keys.status(forger))
            seen: list[str] = []

            def marked() -> list[str]:
                status.put_bytes(b"mark")
                return gather(seen, marks)

            wait_for(marked, 20.0, 0.2)
            assert seen, f"{forger}'s own status never came through"
        heard = got.drain()
    return heard


def _cmd_vel_heard(profile: Path, endpoint: str, forger: str) -> list[str]:
    """What a ROS 2 robot (the ros2_robot identity) hears on cmd_vel from ``forger``."""
    from vservo.shared.ros2.wire import TWIST

    return _heard(profile, endpoint, forger, f"0/cmd_vel/{TWIST.dds}/{TWIST.hash}", "ros2_robot")


@pytest.mark.slow
def test_only_the_operator_and_the_ros2_bridge_pause_and_resume_servoing(
    profile: Path, robot_host: str
) -> None:
    """``vservo servo resume`` lets the controller move the robot: only the operator's and
    the ROS 2 bridge's identities may send it (and ``~/enable``)."""
    from vservo.shared.keys import Keys
    from vservo.shared.ros2.wire import BOOL

    request = Keys("secure").servo_request
    enable = f"0/vservo/enable/{BOOL.dds}/{BOOL.hash}"
    for forger in ("camera", "simulator", "features"):
        assert _heard(profile, robot_host, forger, request, "controller") == [], forger
        assert _heard(profile, robot_host, forger, enable, "ros2") == [], forger
    for sender in ("operator", "ros2"):
        assert _heard(profile, robot_host, sender, request, "controller") == ["heard"], sender
    assert _heard(profile, robot_host, "operator", enable, "ros2") == ["heard"]


def test_only_the_ros2_bridge_identity_publishes_cmd_vel(profile: Path, robot_host: str) -> None:
    for forger in ("operator", "controller", "ros2_camera"):
        assert _cmd_vel_heard(profile, robot_host, forger) == [], forger
    assert _cmd_vel_heard(profile, robot_host, "ros2") == ["heard"]
