"""Several hosts, made of Linux network namespaces: this test's namespace plays the robot's
host, a namespace joined to it by a veth pair plays the compute host. Needs root (to make the
namespaces) and ``ip``; skipped with the reason otherwise.

- The default stack listens on 127.0.0.1 only with scouting off: a session from the other
  namespace, scouting and connecting as hard as it can, receives nothing.
- With the ``multihost`` profile, simulator/camera/recorder here and features/controller
  there, the run converges across the link; cutting the link stops the robot within the
  stale-command timeout, and restoring it resumes the run to convergence.
"""

from __future__ import annotations

import os
import shutil
import signal
import subprocess
import sys
import textwrap
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import REPO, free_port, gather, wait_for
from vservo.shared.bus import Bus, BusConfig, BusError
from vservo.shared.messages import ServoError, State

MULTIHOST = REPO / "deploy" / "zenoh" / "multihost"
VSERVO = [sys.executable, "-m", "vservo.deploy.cli"]


@dataclass
class Hosts:
    netns: str  # the compute host's namespace
    veth: str  # our end of the link
    here: str  # our address on it
    there: str  # the other namespace's address

    def in_other(self, *argv: str) -> list[str]:
        return ["ip", "netns", "exec", self.netns, *argv]

    def link(self, up: bool) -> None:
        subprocess.run(["ip", "link", "set", self.veth, "up" if up else "down"], check=True)


def _ip(*args: str) -> None:
    subprocess.run(["ip", *args], check=True, capture_output=True)


@pytest.fixture
def hosts() -> Iterator[Hosts]:
    if os.geteuid() != 0:
        pytest.skip("network namespaces need root (run the suite as root to include this test)")
    if shutil.which("ip") is None:
        pytest.skip("the ip command (iproute2) is not installed")
    tag = f"{os.getpid() % 100000}"
    net = f"10.{100 + os.getpid() % 100}.{os.getpid() // 100 % 250}"
    h = Hosts(netns=f"vsB{tag}", veth=f"vsa{tag}", here=f"{net}.1", there=f"{net}.2")
    peer = f"vsb{tag}"
    try:
        _ip("netns", "add", h.netns)
    except subprocess.CalledProcessError as exc:
        pytest.skip(f"cannot make a network namespace here: {exc.stderr.decode().strip()}")
    try:
        _ip("link", "add", h.veth, "type", "veth", "peer", "name", peer)
        _ip("link", "set", peer, "netns", h.netns)
        _ip("addr", "add", f"{h.here}/24", "dev", h.veth)
        _ip("link", "set", h.veth, "up")
        _ip("netns", "exec", h.netns, "ip", "addr", "add", f"{h.there}/24", "dev", peer)
        _ip("netns", "exec", h.netns, "ip", "link", "set", peer, "up")
        _ip("netns", "exec", h.netns, "ip", "link", "set", "lo", "up")
        yield h
    finally:
        subprocess.run(["ip", "link", "del", h.veth], capture_output=True)
        subprocess.run(["ip", "netns", "del", h.netns], capture_output=True)


class Proc:
    """A background command with its output collected."""

    def __init__(self, argv: list[str]) -> None:
        self.lines: list[str] = []
        self.proc = subprocess.Popen(
            argv,
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            stdin=subprocess.DEVNULL,
        )
        threading.Thread(
            target=self.lines.extend, args=(self.proc.stdout or [],), daemon=True
        ).start()

    def stop(self) -> int:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
        try:
            return self.proc.wait(timeout=60)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            return self.proc.wait()

    def output(self) -> str:
        return "".join(self.lines)


def _join(conf: BusConfig) -> Bus | None:
    """An open client session, or None while nothing listens yet (a client refuses to open
    until the router does)."""
    try:
        bus = Bus(conf)
        bus.open()
        return bus
    except BusError:
        return None


# Joins as a peer with multicast scouting on and connects to the given endpoints; prints how
# many samples of vservo/** it received in the given seconds.
EAVESDROP = textwrap.dedent(
    """
    import json, sys, time, zenoh
    conf = zenoh.Config()
    conf.insert_json5("mode", '"peer"')
    conf.insert_json5("scouting/multicast/enabled", "true")
    conf.insert_json5("connect/endpoints", json.dumps(sys.argv[2:]))
    got = []
    with zenoh.open(conf) as s:
        s.declare_subscriber("vservo/**", lambda sample: got.append(1))
        time.sleep(float(sys.argv[1]))
    print("received", len(got))
    """
)


@pytest.mark.slow
def test_the_default_stack_cannot_be_joined_from_another_host(hosts: Hosts, tmp_path: Path) -> None:
    port = free_port()
    stack = Proc(
        [
            *VSERVO,
            "up",
            "--endpoint",
            f"tcp/127.0.0.1:{port}",
            "--robot",
            "lonely",
            "--record",
            str(tmp_path / "lonely.rrd"),
        ]
    )
    try:
        opened = wait_for(
            lambda: _join(BusConfig(robot="lonely", connect=(f"tcp/127.0.0.1:{port}",))),
            120.0,
            interval=0.5,
        )
        assert opened, stack.output()
        with opened as bus:
            states = bus.subscribe({bus.keys.state: State}, depth=64)
            assert wait_for(lambda: states.get(0.5) is not None, 120.0), stack.output()
        # The stack is live here; from the other namespace, every address of this host.
        spy = subprocess.run(
            hosts.in_other(
                sys.executable,
                "-c",
                EAVESDROP,
                "5",
                f"tcp/{hosts.here}:{port}",
                f"tcp/127.0.0.1:{port}",
            ),
            capture_output=True,
            text=True,
            timeout=60,
            cwd=REPO,
        )
        assert "received 0" in spy.stdout, spy.stdout + spy.stderr
    finally:
        assert stack.stop() == 130, stack.output()  # stopped by Ctrl-C


@pytest.mark.slow
def test_a_run_across_two_hosts_converges_and_a_cut_link_stops_the_robot(
    hosts: Hosts, tmp_path: Path
) -> None:
    port, robot = free_port(), "twohosts"
    hub = f"tcp/{hosts.here}:{port}"
    # A slower approach (a lower gain): time to cut the link mid-run.
    common = ["--profile", str(MULTIHOST), "--robot", robot]
    common += ["--set", 'run.mode="realtime"', "--set", "control.gain=0.4"]
    robot_host = Proc(
        [
            *VSERVO,
            "up",
            *common,
            "--stack",
            "deploy/stacks/robot-host.toml",
            "--endpoint",
            hub,
            "--record",
            str(tmp_path / "two.rrd"),
        ]
    )
    compute = None
    conf = BusConfig(robot=robot, connect=(hub,), config_file=str(MULTIHOST / "service.json5"))
    try:
        opened = wait_for(lambda: _join(conf), 120.0, interval=0.5)
        assert opened, robot_host.output()
        with opened as bus:
            states = bus.subscribe({bus.keys.state: State}, depth=100_000)
            errors = bus.subscribe({bus.keys.servo_error: ServoError}, depth=100_000)
            assert wait_for(lambda: states.get(0.5) is not None, 120.0), robot_host.output()
            compute = Proc(
                hosts.in_other(
                    *VSERVO,
                    "up",
                    *common,
                    "--stack",
                    "deploy/stacks/vision-host.toml",
                    "--connect",
                    hub,
                )
            )
            seen: list[ServoError] = []

            def moving() -> bool:
                seen.extend(errors.drain())
                return len(seen) >= 10 and seen[-1].mean_px > 3.0

            assert wait_for(moving, 120.0), robot_host.output() + compute.output()
            states.drain()
            hosts.link(up=False)
            cut_at = time.monotonic()
            timeline: list[tuple[float, State]] = []
            while time.monotonic() < cut_at + 3.0:
                st = states.get(0.05)
                if st is not None:
                    timeline.append((time.monotonic() - cut_at, st))
            hosts.link(up=True)
            zero = next((t for t, st in timeline if not np.any(st.twist)), None)
            print(f"link cut: zero velocity after {zero} s (stale_command_s 0.5)")
            assert zero is not None, "the robot kept moving with the link cut"
            after = [st for t, st in timeline if t >= zero]
            assert after and all(not np.any(st.twist) for st in after), "it moved again"
            # Restored: the run picks up and converges.
            assert wait_for(lambda: (s := gather(seen, errors)) and s[-1].converged, 120.0), (
                robot_host.output() + compute.output()
            )
    finally:
        hosts.link(up=True)
        codes = [compute.stop() if compute else 130, robot_host.stop()]
    assert codes == [130, 130], robot_host.output() + (compute.output() if compute else "")
