"""Shared fixtures: free loopback ports, unique namespaces, a hub bus session, service
processes, and real photographs from scikit-image."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import pytest

from vservo.deploy.catalogue import scenario_file
from vservo.deploy.processes import free_port
from vservo.shared.bus import Bus, BusConfig
from vservo.shared.config import CameraConfig
from vservo.shared.geometry.lens import Lens
from vservo.shared.messages import (
    Command,
    Episode,
    Image,
    Matches,
    Message,
    PreflightReport,
    ServoError,
    ServoRequest,
    State,
    Status,
)

T = TypeVar("T")

REPO = Path(__file__).resolve().parent.parent


# The default camera (640×480, f 600 px, no distortion) as an Image's fields carry it.
PINHOLE = Lens.of_config(CameraConfig()).fields()
K = PINHOLE["camera_matrix"]

# One valid example of every message that crosses the bus.
VALID_MESSAGES: dict[type[Message], Message] = {
    State: State(seq=3, stamp=0.3, pose=np.array([0.1, -0.2, 0.05]), twist=np.zeros(3)),
    Image: Image(
        seq=1, stamp=0.1, pose=np.zeros(3), pixels=np.zeros((8, 9, 3), np.uint8), **PINHOLE
    ),
    Matches: Matches(
        seq=2,
        stamp=0.2,
        desired_xy=np.ones((4, 2), np.float32),
        current_xy=np.ones((4, 2), np.float32),
        score=np.full(4, 0.5, np.float32),
        inlier=np.array([True, False, True, True]),
        homography=np.eye(3),
        keypoints_xy=np.zeros((5, 2), np.float32),
        camera_matrix=K,
        width=640,
        height=480,
        timings_ms={"detect": 1.0},
        estimator_stats={"inliers": 3.0},
    ),
    ServoError: ServoError(seq=2, stamp=0.2, error=np.zeros(8), mean_px=1.5),
    Command: Command(seq=2, stamp=0.2, model="planar3", values=np.array([0.1, 0.0, -0.2])),
    ServoRequest: ServoRequest(seq=0, stamp=1.0, action="pause", by="test"),
    PreflightReport: PreflightReport(
        seq=4, stamp=0.4, passed=False, verdicts={"turn": "inverted"}, details={"turn": "…"}
    ),
    Status: Status(seq=0, stamp=1.0, service="camera", pid=12, counters={"published": 3}),
    Episode: Episode(seq=2, stamp=1.0, args={"camera": "--scenario a.toml", "simulator": ""}),
}


@pytest.fixture
def endpoint() -> str:
    return f"tcp/127.0.0.1:{free_port()}"


@pytest.fixture
def robot() -> str:
    return f"t{uuid.uuid4().hex[:10]}"


@pytest.fixture
def hub(endpoint: str, robot: str) -> Iterator[Bus]:
    """A bus session listening on ``endpoint``: what services under test connect to."""
    with Bus(BusConfig(robot=robot, listen=(endpoint,), connect=())) as bus:
        yield bus


class ServiceProcess:
    """A real ``python -m vservo.services.<name>`` process; its output is collected in ``lines``."""

    def __init__(self, name: str, args: list[str]) -> None:
        self.name = name
        self.lines: list[str] = []
        if "--scenario" not in args:  # what the supervisor passes when it starts one
            args = ["--scenario", str(scenario_file("paper-exp1")), *args]
        self.proc = subprocess.Popen(
            [sys.executable, "-m", f"vservo.services.{name}", *args],
            cwd=REPO,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())

    def output(self) -> str:
        return "\n".join(self.lines)

    def wait(self, timeout: float = 15.0) -> int:
        """Wait for the process to exit and for its output to be read to the end: the last
        lines it wrote are still in the pipe when it exits."""
        code = self.proc.wait(timeout=timeout)
        self._reader.join(timeout=timeout)
        assert not self._reader.is_alive(), f"{self.name}: its output never ended"
        return code

    def stop(self, timeout: float = 15.0) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
        return self.wait(timeout)


@pytest.fixture
def start_service(endpoint: str, robot: str, hub: Bus) -> Iterator:
    """``start_service(name, *args, scenario=...)``: start a service connected to the hub and
    wait for its liveliness token."""
    started: list[ServiceProcess] = []

    def start(
        name: str,
        *args: str,
        scenario: str = "paper-exp1",
        ready_timeout: float = 60.0,
        wait_ready: bool = True,
    ) -> ServiceProcess:
        svc = ServiceProcess(
            name,
            ["--scenario", str(scenario_file(scenario)), "--robot", robot, "--connect", endpoint]
            + list(args),
        )
        started.append(svc)
        if not wait_ready:
            return svc
        missing = hub.wait_alive([name], timeout=ready_timeout)
        assert not missing, f"{name} not ready:\n{svc.output()}"
        return svc

    yield start
    for svc in started:
        if svc.proc.poll() is None:
            svc.stop()


def wait_for(predicate: Callable[[], Any], timeout: float, interval: float = 0.05) -> Any:
    """Poll ``predicate`` until it returns something truthy or ``timeout`` passes; its last
    value."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    return predicate()


def resend_until_answered(send: Callable[[], Any], inbox: Any, timeout: float) -> list:
    """Call ``send`` every 0.25 s until ``inbox`` holds an answer; everything it got (empty
    after ``timeout``). Images travel latest-wins (congestion control DROP), so one frame
    alone may be lost under load: a test sends again, as lockstep re-sends its state and a
    camera streams."""
    got: list = []
    wait_for(lambda: send() or gather(got, inbox), timeout, 0.25)
    return got


def gather(seen: list[T], inbox: Any) -> list[T]:
    """``seen`` with everything queued in ``inbox`` appended (for ``wait_for`` predicates)."""
    seen.extend(inbox.drain())
    return seen


@pytest.fixture(scope="session")
def photos() -> dict[str, np.ndarray]:
    """Real photographs shipped with scikit-image, as uint8 grey images."""
    import skimage.data
    from skimage.color import rgb2gray

    out = {}
    for name in ("astronaut", "coffee", "chelsea", "rocket"):
        img = getattr(skimage.data, name)()
        out[name] = (rgb2gray(img) * 255).round().astype(np.uint8)
    out["camera"] = skimage.data.camera()
    return out


def alive(pids: set[int]) -> set[int]:
    """The processes of ``pids`` that still run (a zombie is gone: it only waits for its
    parent to read its exit code)."""
    out = set()
    for p in pids:
        try:
            state = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if state != "Z":
            out.add(p)
    return out


def descendants(pid: int) -> set[int]:
    """Every living descendant of ``pid`` (from /proc)."""
    parent: dict[int, int] = {}
    for entry in Path("/proc").iterdir():
        if entry.name.isdigit():
            try:
                stat = (entry / "stat").read_text()
            except OSError:
                continue
            parent[int(entry.name)] = int(stat.rsplit(")", 1)[1].split()[1])
    out: set[int] = set()
    frontier = {pid}
    while frontier:
        frontier = {c for c, p in parent.items() if p in frontier} - out
        out |= frontier
    return out


def cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


def vservo(
    *args: str, cwd: Path = REPO, timeout: float = 300.0
) -> subprocess.CompletedProcess[str]:
    """``vservo ARGS`` from this repository's code, run to its end in ``cwd``, its output
    captured (``timeout`` s at most)."""
    return subprocess.run(
        [sys.executable, "-m", "vservo.deploy.cli", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=timeout,
        stdin=subprocess.DEVNULL,
        env=dict(os.environ, PYTHONPATH=str(REPO)),
    )


class VservoProcess:
    """``vservo ARGS`` in a process group of its own, as a terminal starts it; its output is
    collected and its descendants remembered while it runs."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "vservo.deploy.cli", *args],
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO)),
        )
        self.out: list[str] = []
        self.err: list[str] = []
        self.seen: set[int] = set()
        assert self.proc.stdout is not None and self.proc.stderr is not None
        self._readers = [
            threading.Thread(target=self.out.extend, args=(self.proc.stdout,), daemon=True),
            threading.Thread(target=self.err.extend, args=(self.proc.stderr,), daemon=True),
        ]
        for t in self._readers:
            t.start()

    def running(self, what: str) -> bool:
        """True once a descendant whose command line holds ``what`` runs (remembering all)."""
        kids = descendants(self.proc.pid)
        self.seen |= kids
        return any(what in cmdline(k) for k in kids)

    def said(self, text: str) -> bool:
        self.seen |= descendants(self.proc.pid)
        return any(text in line for line in self.out + self.err)

    def ctrl_c(self) -> int:
        self.seen |= descendants(self.proc.pid)
        os.killpg(self.proc.pid, signal.SIGINT)
        code = self.proc.wait(timeout=10.0)  # raises if it has not stopped within 10 s
        for t in self._readers:
            t.join(timeout=10.0)
        return code

    def left(self) -> set[int]:
        """The descendants seen that still run."""
        return alive(self.seen)

    def told(self) -> str:
        return "".join(self.out) + "".join(self.err)
