"""The first real robot, end to end through the ``vservo`` command and real processes: the
templates followed as docs/ros2.md says (robot on its goal → capture → move it → check →
run) on vservo's simulated ROS 2 robots, a wide-angle lens with and without its
calibration, a base that ignores what it is told, the pre-flight check, and pausing a
running stack."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
import tomllib
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from tests.conftest import REPO, vservo, wait_for
from vservo.deploy.processes import free_port
from vservo.deploy.status import query_status
from vservo.shared.bus import Bus, BusConfig
from vservo.shared.messages import Command, ServoError

WIDE = "[-0.25, 0.0, 0.0, 0.0, 0.0]"


class Up:
    """``vservo up ARGS`` in the background, its output collected."""

    def __init__(self, *args: str, cwd: Path = REPO) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "vservo.deploy.cli", "up", *args],
            cwd=cwd,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            stdin=subprocess.DEVNULL,
            env=dict(os.environ, PYTHONPATH=str(REPO)),
        )
        self.lines: list[str] = []
        threading.Thread(
            target=lambda: self.lines.extend(self.proc.stdout or []), daemon=True
        ).start()

    def told(self) -> str:
        return "".join(self.lines)

    def ctrl_c(self) -> int:
        self.proc.send_signal(signal.SIGINT)
        return self.proc.wait(timeout=60)

    def kill(self) -> None:
        if self.proc.poll() is None:
            self.proc.kill()
            self.proc.wait()


def _edit(path: Path, changes: dict[str, dict[str, Any]]) -> None:
    """Set fields of a scenario file, as a user edits it (the rest, comments too, stays)."""
    lines = path.read_text().splitlines()
    section = ""
    done: set[tuple[str, str]] = set()
    for i, line in enumerate(lines):
        if line.startswith("["):
            section = line.strip("[] ")
            continue
        key = line.split("=", 1)[0].strip()
        if key in changes.get(section, {}):
            lines[i] = f"{key} = {json.dumps(changes[section][key])}"
            done.add((section, key))
    for section, fields in changes.items():
        extra = [f"{k} = {json.dumps(v)}" for k, v in fields.items() if (section, k) not in done]
        if extra:
            at = lines.index(f"[{section}]") + 1 if f"[{section}]" in lines else len(lines)
            if f"[{section}]" not in lines:
                lines.append(f"[{section}]")
                at = len(lines)
            lines[at:at] = extra
    path.write_text("\n".join(lines) + "\n")
    tomllib.loads(path.read_text())


Edits = dict[str, dict[str, Any]]


def _from_zero(
    tmp_path: Path, template: str, sim: Edits, start: dict[str, Any]
) -> tuple[Path, str, subprocess.CompletedProcess[str]]:
    """docs/ros2.md's walk-through, word for word on a simulated ROS 2 robot: write the
    template, edit it, put the robot on its goal, capture the goal image, move the robot,
    run (the template runs the pre-flight check first)."""
    r = vservo("init", template, "my-robot.toml", cwd=tmp_path)
    assert r.returncode == 0, r.stdout + r.stderr
    scenario = tmp_path / "my-robot.toml"
    assert "MEASURE" in scenario.read_text() and "EDIT" in scenario.read_text()
    _edit(scenario, {**sim, "ros2": {"router": "", "simulate_robot": True, **sim.get("ros2", {})}})
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    # the robot's own ROS 2 stack: here vservo's simulated robot alone, on its goal
    up = Up(
        "--scenario", str(scenario), "--stack", "ros2-robot", "--endpoint", endpoint, cwd=tmp_path
    )
    try:
        assert wait_for(lambda: query_status("robot0", endpoint, timeout=1.0), 120.0, 0.5), (
            up.told()
        )
        r = vservo(
            "capture",
            "goal.png",
            "--scenario",
            "my-robot.toml",
            "--endpoint",
            endpoint,
            "--timeout",
            "30",
            cwd=tmp_path,
        )
        assert r.returncode == 0, r.stdout + r.stderr + up.told()
        assert "[camera]  # camera_info" in r.stdout, r.stdout
        lens = [line for line in r.stdout.splitlines() if line.startswith("distortion =")]
        want = sim.get("camera", {}).get("distortion", [])  # camera_info's lens, printed
        assert lens == [f"distortion = [{', '.join(f'{c:g}' for c in want)}]"], r.stdout
        assert up.ctrl_c() == 130, up.told()
    finally:
        up.kill()
    _edit(scenario, {"start": start})
    out = tmp_path / "run.json"
    run = vservo(
        "run",
        "--scenario",
        "my-robot.toml",
        "--endpoint",
        endpoint,
        "--json",
        str(out),
        "--verbose",
        cwd=tmp_path,
    )
    return out, endpoint, run


@pytest.mark.slow
@pytest.mark.alone  # a real-time pre-flight check: its probes need the machine's pace
def test_a_turtlebot_from_zero_with_a_wide_angle_lens(tmp_path: Path) -> None:
    sim: Edits = {
        "camera": {"distortion": [-0.25, 0.0, 0.0, 0.0, 0.0]},  # what its camera_info says
        "target": {"texture": "astronaut.png", "width_m": 0.8, "height_m": 0.8},
        "run": {"max_iterations": 600},
    }
    out, _, run = _from_zero(
        tmp_path, "turtlebot", sim, {"x_m": 0.08, "z_m": 0.1, "theta_rad": 0.1}
    )
    told = run.stdout + run.stderr
    assert run.returncode == 0, told
    summary = json.loads(out.read_text())
    assert summary["converged"] and summary["stopped"] is None
    axes = {"forward": "right", "turn": "right"}
    assert summary["preflight"] == {"passed": True, "failure": None, "axes": axes}, summary
    # a real robot's pose is not known: no figure stands in for it
    assert summary["path_length_m"] is None and summary["final_pose_error"] is None
    assert "render" not in summary["stage_ms"] and "undistort" in summary["stage_ms"]
    assert "path          unknown" in run.stdout and "pose error    unknown" in run.stdout
    assert "the base ignores" not in told  # odometry agrees with what was sent


@pytest.mark.slow
@pytest.mark.alone  # a real-time pre-flight check: its probes need the machine's pace
def test_an_arm_through_moveit_servo_from_zero(tmp_path: Path) -> None:
    sim: Edits = {
        "robot": {
            "camera_xyz_m": [0.0, 0.0, 0.13],
            "max_linear_mps": 0.25,
            "max_angular_rps": 0.6,
        },
        "target": {
            "texture": "astronaut.png",
            "width_m": 0.4,
            "height_m": 0.4,
            "distance_m": 0.75,
        },
        "run": {"max_iterations": 600},
    }
    start = {"cMo": [0.03, -0.02, 0.8, 3.0, -3.0, 10.0]}
    out, _, run = _from_zero(tmp_path, "moveit-arm", sim, start)
    assert run.returncode == 0, run.stdout + run.stderr
    summary = json.loads(out.read_text())
    assert summary["converged"] and summary["preflight"]["passed"], summary
    assert set(summary["preflight"]["axes"]) == {"vx", "vy", "vz", "ωx", "ωy", "ωz"}


@pytest.mark.slow
@pytest.mark.alone  # a real-time pre-flight check: its probes need the machine's pace
def test_a_wide_angle_lens_converges_with_its_calibration_and_is_stopped_without(
    tmp_path: Path,
) -> None:
    """k1 = −0.25 on a differential base, through the whole stack: with the lens in the
    scenario the run converges; left out, the robot drives off until the travel bound stops
    it, `vservo run` says why and exits 4, and the robot holds still."""
    common = ["--scenario", "unicycle-exp1", "--endpoint", f"tcp/127.0.0.1:{free_port()}"]
    good = vservo(
        "run", *common, "--set", f"camera.distortion={WIDE}", "--record", str(tmp_path / "good.rrd")
    )
    assert good.returncode == 0, good.stdout + good.stderr
    assert "undistort" in good.stdout
    out = tmp_path / "bad.json"
    bad = vservo(
        "run",
        *common,
        "--set",
        f"perturbations.distortion={WIDE}",
        "--record",
        str(tmp_path / "bad.rrd"),
        "--json",
        str(out),
    )
    assert bad.returncode == 4, bad.stdout + bad.stderr
    summary = json.loads(out.read_text())
    assert summary["stopped"].startswith("wandering: the camera has travelled")
    assert "converged     NO: servoing stopped at frame" in bad.stdout, bad.stdout


@pytest.mark.slow
@pytest.mark.alone  # a real-time pre-flight check: its probes need the machine's pace
def test_check_passes_a_robot_and_catches_a_base_that_turns_the_wrong_way(
    tmp_path: Path,
) -> None:
    common = ["--scenario", "unicycle-exp1", "--endpoint", f"tcp/127.0.0.1:{free_port()}"]
    ok = vservo("check", *common, "--record", str(tmp_path / "ok.rrd"))
    assert ok.returncode == 0, ok.stdout + ok.stderr
    assert "pre-flight check passed" in ok.stdout and "turn     right" in ok.stdout, ok.stdout
    wrong = vservo(
        "check",
        *common,
        "--set",
        "perturbations.command_scale=[1.0, -1.0]",
        "--record",
        str(tmp_path / "wrong.rrd"),
    )
    assert wrong.returncode == 4, wrong.stdout + wrong.stderr
    assert "pre-flight check FAILED" in wrong.stdout and "turn     inverted" in wrong.stdout


@pytest.mark.slow
@pytest.mark.alone  # a real-time pre-flight check: its probes need the machine's pace
def test_a_differential_base_told_planar3_is_caught_by_odometry_and_the_progress_checker(
    tmp_path: Path,
) -> None:
    """The first real robot's other failure: a differential base servoed with the planar3
    law (said holonomic). The base ignores linear.y; the odometry check says so, naming the
    fix, and the progress checker stops the run instead of servoing on in silence."""
    out = tmp_path / "run.json"
    run = vservo(
        "run",
        "--scenario",
        "ros2-loop",
        "--endpoint",
        f"tcp/127.0.0.1:{free_port()}",
        "--set",
        'ros2.simulated_base="differential"',
        "--set",
        "run.progress_window_s=5.0",
        "--record",
        str(tmp_path / "run.rrd"),
        "--json",
        str(out),
        "--verbose",
    )
    told = run.stdout + run.stderr
    assert run.returncode == 4, told
    assert json.loads(out.read_text())["stopped"].startswith("no progress"), told
    assert "the base ignores linear.y" in told and "robot.model = 'unicycle'" in told, told
    checked = vservo(
        "check",
        "--scenario",
        "ros2-loop",
        "--endpoint",
        f"tcp/127.0.0.1:{free_port()}",
        "--set",
        'ros2.simulated_base="differential"',
        "--record",
        str(tmp_path / "check.rrd"),
    )
    assert checked.returncode == 4 and "lateral  ignored" in checked.stdout, checked.stdout


@pytest.mark.slow
def test_servo_pauses_and_resumes_a_running_stack(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    up = Up(
        "--scenario",
        "paper-exp1",
        "--endpoint",
        endpoint,
        "--robot",
        "teleop",
        "--set",
        'run.mode="realtime"',
        "--set",
        'run.start="paused"',
        "--record",
        str(tmp_path / "run.rrd"),
    )
    servo = ["--robot", "teleop", "--endpoint", endpoint]
    try:
        assert wait_for(lambda: query_status("teleop", endpoint, timeout=1.0), 120.0, 0.5)
        with Bus(BusConfig(robot="teleop", connect=(endpoint,))) as bus:
            errors = bus.subscribe({bus.keys.servo_error: ServoError}, depth=4096)
            commands = bus.subscribe({bus.keys.command: Command}, depth=4096)
            first = errors.get(60.0)
            assert first is not None and first.servo == "paused", up.told()
            r = vservo("servo", "resume", *servo, timeout=60)
            assert r.returncode == 0 and "servo running" in r.stdout, r.stdout + r.stderr
            moving = wait_for(lambda: [c for c in commands.drain() if np.any(c.values)], 20.0)
            assert moving, up.told()
            r = vservo("servo", "pause", *servo, timeout=60)
            assert r.returncode == 0 and "servo paused: paused (vservo servo)" in r.stdout
            errors.drain()
            after = wait_for(lambda: [e for e in errors.drain() if e.servo == "paused"], 10.0)
            assert after, up.told()
            commands.drain()
            later = wait_for(lambda: errors.drain(), 10.0)  # frames go on; commands do not
            assert later and all(e.servo == "paused" for e in later)
            assert not [c for c in commands.drain() if np.any(c.values)]
        status = vservo("status", *servo, timeout=60)
        assert "controller: servo paused: paused (vservo servo)" in status.stdout, status.stdout
        nobody = vservo(
            "servo",
            "resume",
            "--robot",
            "nobody",
            "--endpoint",
            endpoint,
            "--timeout",
            "1",
            timeout=60,
        )
        assert nobody.returncode == 1, nobody.stdout + nobody.stderr
        assert "no controller of robot 'nobody' listens on" in nobody.stderr
        assert up.ctrl_c() == 130, up.told()
    finally:
        up.kill()
