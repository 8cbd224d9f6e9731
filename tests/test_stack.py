"""The whole stack: ``vservo run`` end to end, determinism, the supervisor's status, restarts
and bad input, each with real processes on a loopback Zenoh."""

from __future__ import annotations

import functools
import io
import json
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest

from tests.conftest import REPO, free_port, gather, vservo, wait_for
from vservo.deploy.catalogue import load_scenario, scenario_file
from vservo.deploy.cpu_latency import PM_QOS_FILE, effective_latency_us
from vservo.deploy.supervisor import SERVICE_ENV, Supervisor
from vservo.shared.bus import Bus, BusConfig
from vservo.shared.geometry.camera import target_in_view
from vservo.shared.keys import SERVICES, Keys
from vservo.shared.messages import State
from vservo.shared.recording import entities as E
from vservo.shared.recording import read_run
from vservo.shared.topology import inputs

SUMMARY_FIELDS = {
    "scenario",
    "converged",
    "stopped",
    "iterations",
    "final_feature_error_px",
    "final_pose_error",
    "lost_frames",
    "min_target_in_view",
    "inlier_ratio",
    "inlier_ratio_min",
    "path_length_m",
    "straight_line_m",
    "joint_limit_margin_rad",
    "recording",
    "detector",
    "estimator",
    "restarts",
    "stage_ms",
    "wall_s",
    "preflight",
}
VSERVO = [sys.executable, "-m", "vservo.deploy.cli"]


def _vservo(*args: str, timeout: float = 240.0) -> subprocess.CompletedProcess[str]:
    """Run the CLI; ``vservo run`` with the services' logs, which a failure then shows."""
    verbose = ["--verbose"] if args[0] == "run" else []
    try:
        return vservo(*args, *verbose, timeout=timeout)
    except subprocess.TimeoutExpired as exc:
        out = exc.stdout.decode() if isinstance(exc.stdout, bytes) else (exc.stdout or "")
        raise AssertionError(
            f"vservo {' '.join(args)} still running after {timeout} s:\n{out}"
        ) from None


def _run(tmp_path: Path, tag: str) -> dict:
    out = tmp_path / f"{tag}.json"
    proc = _vservo(
        "run",
        "--scenario",
        "paper-exp1",
        "--json",
        str(out),
        "--record",
        str(tmp_path / f"{tag}.rrd"),
        "--endpoint",
        f"tcp/127.0.0.1:{free_port()}",
        "--robot",
        f"e2e{tag}",
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "converged     yes" in proc.stdout and "vservo view " in proc.stdout
    # No process of a healthy run sends a message another one rejects (a recorder once
    # published status with seq −1 until its first frame).
    assert "malformed" not in proc.stdout + proc.stderr, proc.stdout + proc.stderr
    return json.loads(out.read_text())


@pytest.mark.slow
def test_run_converges_and_lockstep_runs_repeat_exactly(tmp_path: Path) -> None:
    a, b = _run(tmp_path, "a"), _run(tmp_path, "b")
    assert set(a) == SUMMARY_FIELDS
    assert a["converged"] is True and a["scenario"] == "paper-exp1"
    assert 10 < a["iterations"] <= 300
    assert a["final_feature_error_px"] < 0.5
    pe = a["final_pose_error"]
    assert abs(pe["x_m"]) < 0.005 and abs(pe["z_m"]) < 0.005 and abs(pe["theta_rad"]) < 0.005
    assert a["restarts"] == dict.fromkeys(SERVICES, 0)
    assert {"render", "detect", "match", "estimate", "control"} <= set(a["stage_ms"])
    assert (a["detector"], a["estimator"]) == ("surf", "prosac")
    # Determinism: everything but the recording path and the timings is identical.
    for key in SUMMARY_FIELDS - {"recording", "wall_s", "stage_ms"}:
        assert a[key] == b[key], key
    # The recording holds every frame of the run.
    from rerun.chunk import RrdReader

    rows = sum(
        c.num_rows
        for c in RrdReader(a["recording"]).stream().to_chunks()
        if str(c.entity_path) == "/servo/mean_px"
    )
    assert rows >= a["iterations"]


@pytest.mark.slow
def test_run_with_a_bad_scenario_names_the_field(tmp_path: Path) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "bad"\n[robot]\nmodel = "tank"\n')
    proc = _vservo("run", "--scenario", str(bad))
    assert proc.returncode == 2
    assert f"{bad}: robot.model: 'tank' is not one of planar3, unicycle" in proc.stderr
    proc = _vservo("run", "--set", "control.gain=-1")
    assert proc.returncode == 2 and "control.gain: must be in (0, 20]" in proc.stderr
    taken = tmp_path / "taken.rrd"
    taken.write_bytes(b"")
    proc = _vservo("run", "--record", str(taken))
    assert proc.returncode == 3 and "exists already" in proc.stderr


@pytest.mark.slow
def test_up_exits_non_zero_when_a_service_keeps_failing(tmp_path: Path) -> None:
    blocker = tmp_path / "not-a-dir"
    blocker.write_text("")  # the recorder cannot create its folder: it crashes every time
    proc = _vservo(
        "up",
        "--endpoint",
        f"tcp/127.0.0.1:{free_port()}",
        "--robot",
        "failing",
        "--record",
        str(blocker / "run.rrd"),
        timeout=180,
    )
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "recorder keeps failing" in proc.stderr
    assert proc.stdout.count("restarting recorder") == 5


def _status(endpoint: str, robot: str) -> dict | None:
    proc = _vservo("status", "--json", "--robot", robot, "--endpoint", endpoint, timeout=60)
    return json.loads(proc.stdout) if proc.returncode == 0 else None


def _rows(status: dict | None) -> dict:
    return {row["name"]: row for row in (status or {}).get("services", [])}


def _start(*args: str, output: int = subprocess.PIPE) -> subprocess.Popen[str]:
    """``vservo ARGS`` in the background, its output on a pipe (or ``output``)."""
    err = subprocess.STDOUT if output == subprocess.PIPE and args[0] == "up" else output
    return subprocess.Popen(
        [*VSERVO, *args], cwd=REPO, stdout=output, stderr=err, text=True, stdin=subprocess.DEVNULL
    )


def _gone(pid: int) -> bool:
    return not Path(f"/proc/{pid}").exists()


def _data_inputs(keys: Keys, service: str) -> list[str]:
    """The keys a service subscribes to that one can publish on (not a wildcard)."""
    return [k for k in inputs(keys, service) if "*" not in k]


def _wait_ready(endpoint: str, robot: str) -> dict | None:
    """The supervisor's status once every service is ready, or None after 90 s."""
    return wait_for(
        lambda: (
            (s := _status(endpoint, robot))
            and all(r["state"] == "ready" for r in s["services"])
            and s
        ),
        90.0,
        interval=0.3,
    )


@pytest.mark.slow
def test_up_status_bad_input_restart_and_clean_stop(tmp_path: Path) -> None:
    endpoint, robot = f"tcp/127.0.0.1:{free_port()}", "uptest"
    up = _start(
        "up", "--endpoint", endpoint, "--robot", robot, "--record", str(tmp_path / "up.rrd")
    )
    lines: list[str] = []
    threading.Thread(target=lines.extend, args=(up.stdout or [],), daemon=True).start()
    try:
        ready = _wait_ready(endpoint, robot)
        assert ready, "".join(lines)
        rows = _rows(ready)
        assert set(rows) == set(SERVICES)
        assert all(r["pid"] and r["restarts"] == 0 for r in rows.values())
        # Malformed messages on every key a service subscribes to: dropped and counted.
        keys = Keys(robot)
        with Bus(BusConfig(robot=robot, connect=(endpoint,))) as bus:
            pubs = {
                key: bus.publisher(key) for name in SERVICES for key in _data_inputs(keys, name)
            }
            assert not bus.wait_alive(SERVICES, 10.0)
            garbage = [
                b"",
                b"\xc1\xc1",
                msgpack.packb({"schema": "vservo.state", "v": 99}),
                msgpack.packb([1, 2, 3]),
            ]

            def counted() -> dict | None:
                # Re-sent until counted: a session that has just joined can lose its first
                # messages to a peer it is still linking up with (see Bus.wait_alive).
                for pub in pubs.values():
                    for payload in garbage:
                        pub.put_bytes(payload)
                s = _rows(_status(endpoint, robot))
                ok = all(
                    s.get(name, {}).get("rejected", {}).get(key, 0) >= len(garbage)
                    for name in SERVICES
                    for key in _data_inputs(keys, name)
                )
                return s if ok else None

            rows = wait_for(counted, 30.0, interval=0.5)
            seen = {n: r["rejected"] for n, r in _rows(_status(endpoint, robot)).items()}
            assert rows, f"rejected counts: {seen}"
            assert all(r["state"] == "ready" and r["restarts"] == 0 for r in rows.values())
        human = _vservo("status", "--robot", robot, "--endpoint", endpoint)
        assert human.returncode == 0 and "controller" in human.stdout
        # A crashed service is restarted.
        os.kill(rows["controller"]["pid"], signal.SIGKILL)
        restarted = wait_for(
            lambda: (
                (r := _rows(_status(endpoint, robot)).get("controller"))
                and r["restarts"] == 1
                and r["state"] == "ready"
                and r
            ),
            60.0,
            interval=0.5,
        )
        assert restarted and restarted["pid"] != rows["controller"]["pid"], "".join(lines)
        pids = [r["pid"] for r in _rows(_status(endpoint, robot)).values()]
    finally:
        up.send_signal(signal.SIGINT)
        code = up.wait(timeout=60)
    assert code == 130, "".join(lines)  # stopped by Ctrl-C
    for pid in pids:  # every child is gone
        assert wait_for(functools.partial(_gone, pid), 10.0), pid
    assert any("restarting controller" in line for line in lines)


@pytest.mark.slow
def test_lockstep_robot_holds_still_while_the_controller_is_down(tmp_path: Path) -> None:
    endpoint, robot = f"tcp/127.0.0.1:{free_port()}", "hold"
    sup = Supervisor(
        "paper-exp1",
        robot=robot,
        endpoint=endpoint,
        overrides=["run.resend_s=0.5"],
        service_args={
            "recorder": ["--output", str(tmp_path / "hold.rrd")],
            "simulator": ["--state-file", str(tmp_path / "hold.sim-state")],
        },
        log=lambda line: None,
    )
    sup.start()
    try:
        states = sup.bus.subscribe({sup.bus.keys.state: State}, depth=4096)
        seen: list[State] = []
        assert wait_for(lambda: (s := gather(seen, states)) and s[-1].seq >= 10, 60.0)
        pid = _rows({"services": sup.table()})["controller"]["pid"]
        os.kill(pid, signal.SIGKILL)
        killed_at = time.monotonic()
        assert wait_for(lambda: sup.restarts()["controller"] == 1, 30.0)
        frozen_seq = max(s.seq for s in seen + states.drain())
        # While it was down the simulator only re-sent its state; now the run goes on.
        assert wait_for(lambda: gather(seen, states)[-1].seq >= frozen_seq + 5, 60.0)
        by_seq: dict[int, list[np.ndarray]] = {}
        for s in seen:
            by_seq.setdefault(s.seq, []).append(s.pose)
        for poses in by_seq.values():  # a re-sent state is the same state
            for p in poses:
                np.testing.assert_array_equal(p, poses[0])
        assert len(by_seq[frozen_seq]) >= 2 or time.monotonic() - killed_at < 1.0
        assert sup.failure is None
    finally:
        sup.shutdown()


@pytest.mark.slow
@pytest.mark.parametrize("name", ["unicycle-exp1", "unicycle-approach"])
def test_a_unicycle_robot_reaches_the_pose_with_the_target_in_view(
    tmp_path: Path, name: str
) -> None:
    out, rec = tmp_path / "u.json", tmp_path / "u.rrd"
    proc = _vservo(
        "run",
        "--scenario",
        name,
        "--json",
        str(out),
        "--record",
        str(rec),
        "--endpoint",
        f"tcp/127.0.0.1:{free_port()}",
        "--robot",
        "unicycle",
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(out.read_text())
    assert summary["converged"], summary
    pe = summary["final_pose_error"]
    assert abs(pe["z_m"]) < 0.01 and abs(pe["x_m"]) < 0.01 and abs(pe["theta_rad"]) < 0.01
    sc = load_scenario(name)
    start = np.array([sc.start.x_m, sc.start.z_m, sc.start.theta_rad])
    assert summary["lost_frames"] == 0
    assert summary["min_target_in_view"] >= min(target_in_view(start, sc.target, sc.camera), 0.5)
    assert summary["path_length_m"] >= summary["straight_line_m"] > 0
    # The recording shows the path from above and the camera in 3D, frame by frame, where the
    # simulator put it (rerun's own reader).
    from rerun.chunk import RrdReader

    run = read_run(rec)
    seen: dict[str, dict[int, list[float]]] = {E.TOP_PATH: {}, E.WORLD_CAMERA: {}}
    for chunk in RrdReader(rec).stream().to_chunks():
        entity = str(chunk.entity_path).lstrip("/")
        if entity not in seen or chunk.is_static:
            continue
        batch = chunk.to_record_batch()
        column = "Points2D:positions" if entity == E.TOP_PATH else "Transform3D:translation"
        for frame, value in zip(
            batch.column(E.FRAME).to_pylist(), batch.column(column).to_pylist(), strict=True
        ):
            if value:
                seen[entity][frame] = value[0]
    frames = sorted(run.series[E.pose("x_m")])
    assert len(frames) > 10 and sorted(seen[E.TOP_PATH]) == frames == sorted(seen[E.WORLD_CAMERA])
    for f in frames:
        x, z, _ = run.pose(f)
        np.testing.assert_allclose(seen[E.TOP_PATH][f], [x, -z], atol=1e-6)
        np.testing.assert_allclose(seen[E.WORLD_CAMERA][f], [x, 0.0, z], atol=1e-6)
    if name == "unicycle-exp1":  # today's controller, legs and all, gives the recorded commands
        again = _vservo("replay", str(rec), "--check", "--endpoint", f"tcp/127.0.0.1:{free_port()}")
        assert again.returncode == 0, again.stdout + again.stderr


@pytest.mark.slow
def test_an_arm_reaches_visps_tutorial_goal_through_the_stack(tmp_path: Path) -> None:
    """The Panda with its flange camera, through every service: it converges from ViSP's
    tutorial start, no joint leaves its limits, the recording holds the joints and the camera
    in 3D (rerun's own reader), and today's code replays the commands it recorded."""
    from rerun.chunk import RrdReader

    from vservo.shared.sim.arm import Arm

    out, rec = tmp_path / "arm.json", tmp_path / "arm.rrd"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = _vservo(
        "run",
        "--scenario",
        "arm-visp-tutorial",
        "--json",
        str(out),
        "--record",
        str(rec),
        "--endpoint",
        endpoint,
        "--robot",
        "arm",
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(out.read_text())
    assert summary["converged"] and summary["final_feature_error_px"] < 0.5, summary
    pe = summary["final_pose_error"]
    assert pe["translation_m"] < 0.003 and np.degrees(pe["rotation_rad"]) < 0.3, pe
    assert summary["lost_frames"] == 0 and summary["min_target_in_view"] > 0.5
    run = read_run(rec)
    assert run.arm
    frames = sorted(run.series[E.joint(E.JOINT_NAMES[0])])
    # Every frame of the run, and maybe one more: the state the last command produced before
    # the runner stopped the simulator ("a frame already on its way may still arrive").
    assert frames == list(range(len(frames))), frames
    assert len(frames) - summary["iterations"] in (0, 1), (len(frames), summary["iterations"])
    with Arm(np.eye(4)) as arm:
        lower, upper = arm.limits.lower, arm.limits.upper
    for f in frames:
        q = run.joints(f)
        assert q is not None and np.all(q >= lower) and np.all(q <= upper), (f, q)
    recorded = np.array([run.joints(f) for f in frames[: summary["iterations"]]])
    margin = np.min(np.minimum(recorded - lower, upper - recorded))
    # The run's own figure covers every state it received, the run's frames among them.
    assert 0 < summary["joint_limit_margin_rad"] <= margin + 1e-12, (summary, margin)
    assert "rad inside their limits" in proc.stdout
    cameras, skeletons = 0, 0
    for chunk in RrdReader(rec).stream().to_chunks():
        path = str(chunk.entity_path).lstrip("/")
        if path == E.WORLD_CAMERA and not chunk.is_static:
            batch = chunk.to_record_batch()
            translations = batch.column("Transform3D:translation").to_pylist()
            for frame, t in zip(batch.column(E.FRAME).to_pylist(), translations, strict=True):
                if t:
                    np.testing.assert_allclose(t[0], run.pose(frame)[:3], atol=1e-6)
                    cameras += 1
        if path == E.WORLD_ARM:  # the arm in 3D: from its base to the camera it carries
            batch = chunk.to_record_batch()
            strips = batch.column("LineStrips3D:strips").to_pylist()
            for frame, strip in zip(batch.column(E.FRAME).to_pylist(), strips, strict=True):
                points = np.array(strip[0])
                assert points.shape == (10, 3)
                np.testing.assert_allclose(points[-1], run.pose(frame)[:3], atol=1e-5)
                skeletons += 1
    assert cameras == skeletons == len(frames)
    replayed = tmp_path / "replayed.rrd"
    again = _vservo(
        "replay",
        str(rec),
        "--check",
        "--record",
        str(replayed),
        "--endpoint",
        f"tcp/127.0.0.1:{free_port()}",
    )
    assert again.returncode == 0, again.stdout + again.stderr
    run_again = read_run(replayed)  # the replayed states are an arm's, joints and all
    assert run_again.arm and sorted(run_again.series[E.joint(E.JOINT_NAMES[0])]) == run.frames
    for f in run.frames:  # the frames replayed: those with an image
        np.testing.assert_array_equal(run_again.joints(f), run.joints(f))


@pytest.mark.slow
def test_an_arm_start_out_of_reach_is_one_clear_error_not_a_restart_loop(tmp_path: Path) -> None:
    """2.25 m behind the goal camera is beyond the Panda's reach: the simulator says so once,
    the supervisor does not restart it, and ``vservo run`` names the field."""
    bad = tmp_path / "far.toml"
    text = Path(scenario_file("arm-visp-tutorial")).read_text()
    bad.write_text(text.replace("cMo = [0.15, -0.1, 1.0,", "cMo = [0.15, -0.1, 3.0,"))
    proc = _vservo("run", "--scenario", str(bad), "--endpoint", f"tcp/127.0.0.1:{free_port()}")
    assert proc.returncode == 3, proc.stdout + proc.stderr
    said = [line for line in proc.stderr.splitlines() if line.startswith("vservo run:")]
    assert len(said) == 1 and "simulator refused the configuration: start.cMo" in said[0], said
    assert "cannot reach the camera pose" in said[0] and "choose a start nearer" in said[0]
    assert "restarting simulator" not in proc.stdout + proc.stderr


@pytest.mark.slow
@pytest.mark.alone  # it reads the kernel's CPU latency requests
def test_services_stop_when_the_supervisor_is_killed(tmp_path: Path) -> None:
    endpoint, robot = f"tcp/127.0.0.1:{free_port()}", "orphans"
    baseline = effective_latency_us()  # None where the kernel's file cannot be read
    up = _start(
        "up",
        "--endpoint",
        endpoint,
        "--robot",
        robot,
        "--record",
        str(tmp_path / "o.rrd"),
        "--set",
        'run.mode="realtime"',  # the mode that holds the CPU wake-up latency request
        output=subprocess.DEVNULL,
    )
    try:
        status = _wait_ready(endpoint, robot)
        assert status
        pids = [r["pid"] for r in status["services"]]
        if baseline and os.access(PM_QOS_FILE, os.W_OK):
            assert effective_latency_us() == 0  # the stack's request, held by the supervisor
    finally:
        up.kill()
        up.wait(timeout=10)
    assert effective_latency_us() == baseline  # …which the kill did not leave behind
    for pid in pids:  # the parent-death signal ends every child
        assert wait_for(functools.partial(_gone, pid), 15.0), pid
    # …and the recording they wrote stays readable.
    from rerun.chunk import RrdReader

    assert RrdReader(tmp_path / "o.rrd").stream().to_chunks()


@pytest.mark.slow
def test_run_reports_a_stalled_loop_with_the_services_table(tmp_path: Path) -> None:
    endpoint, robot = f"tcp/127.0.0.1:{free_port()}", "stall"
    run = _start(
        "run",
        "--endpoint",
        endpoint,
        "--robot",
        robot,
        "--record",
        str(tmp_path / "s.rrd"),
        "--set",
        "run.stall_timeout_s=5.0",
        # a run that lasts (300 frames at 10 Hz, none converging) until its features hang
        "--set",
        'run.mode="realtime"',
        "--set",
        "control.convergence_frames=100000",
    )
    try:
        status = _wait_ready(endpoint, robot)
        assert status
        features = _rows(status)["features"]["pid"]
        os.kill(features, signal.SIGSTOP)  # hung, not dead: no restart, the loop stops
        out, err = run.communicate(timeout=120)
    finally:
        if run.poll() is None:
            run.kill()
    assert run.returncode == 3, out + err
    assert "the loop stalled: no new frame for 5 s" in err
    assert "features" in err and "controller" in err


def _deterministic_series(recording: str, frames: int) -> dict[str, dict[int, float]]:
    """A recording's per-frame values of frames 0…frames−1, timings left out."""
    run = read_run(recording)
    return {
        name: {k: v for k, v in values.items() if k < frames}
        for name, values in run.series.items()
        if not name.startswith("timing/")
    }


@pytest.mark.slow
def test_a_served_stack_runs_one_run_after_another_as_fresh_stacks_do(tmp_path: Path) -> None:
    """One stack serves three runs as episodes (a planar robot, a differential-drive one, the
    first again with its camera SIGKILLed halfway): the same processes, and each run's summary
    and recorded frames are those of a fresh stack's run of the same scenario — no state and
    no message of one run reaches the next."""
    from vservo.deploy.runner import RunOptions, run

    def options(scenario: str, tag: str, **kw: Any) -> RunOptions:
        return RunOptions(
            scenario=scenario,
            max_iterations=20,
            record=str(tmp_path / f"{tag}.rrd"),
            quiet_services=True,
            service_log=str(tmp_path / f"{tag}.log"),
            **kw,
        )

    fresh = {
        name: run(
            options(
                name, f"fresh-{name}", robot=f"fresh{i}", endpoint=f"tcp/127.0.0.1:{free_port()}"
            ),
            out=io.StringIO(),
        )
        for i, name in enumerate(("paper-exp1", "unicycle-exp1"))
    }
    killed: list[int] = []

    def kill_camera(seq: int, sup: Supervisor) -> None:
        if seq == 10 and not killed:
            killed.append(sup.children["camera"].pid or 0)
            os.kill(killed[0], signal.SIGKILL)

    sup = Supervisor(
        "paper-exp1",
        robot="served",
        endpoint=f"tcp/127.0.0.1:{free_port()}",
        log=lambda _line: None,
    )
    try:
        served = [run(options("paper-exp1", "served-a"), io.StringIO(), sup)]
        pids = {n: c.pid for n, c in sup.children.items()}
        for pid in pids.values():  # every service's environment as the supervisor sets it
            env = dict(
                v.split(b"=", 1)
                for v in Path(f"/proc/{pid}/environ").read_bytes().split(b"\0")
                if b"=" in v
            )
            for name, value in SERVICE_ENV.items():
                assert env[name.encode()] == os.environ.get(name, value).encode(), name
        served.append(run(options("unicycle-exp1", "served-b"), io.StringIO(), sup))
        assert {n: c.pid for n, c in sup.children.items()} == pids  # the same processes
        served.append(
            run(options("paper-exp1", "served-c", on_frame=kill_camera), io.StringIO(), sup)
        )
        assert killed == [pids["camera"]] and sup.children["camera"].pid != pids["camera"]
        assert sup.episode == 3 and not sup.failure
    finally:
        sup.shutdown()
    compared = SUMMARY_FIELDS - {"recording", "wall_s", "stage_ms", "restarts"}
    for got, name in zip(served, ("paper-exp1", "unicycle-exp1", "paper-exp1"), strict=True):
        want = fresh[name].summary
        same = {k: getattr(got.summary, k) for k in compared}
        assert same == {k: getattr(want, k) for k in compared}, name
        assert got.mismatches == fresh[name].mismatches
        frames = want.iterations
        assert _deterministic_series(got.summary.recording, frames) == _deterministic_series(
            want.recording, frames
        ), name
    assert served[2].summary.restarts["camera"] == 1
    log = (tmp_path / "served-c.log").read_text()  # the restarted camera began in episode 3
    assert log.count("[camera] INFO vservo.camera: episode 3: ") == 2, log


@pytest.mark.slow
def test_the_cluttered_room_converges_with_outliers_rejected(tmp_path: Path) -> None:
    """Experiment 1 in the cluttered room (walls, furniture, distractor posters behind and
    around the target): the background's matches are outliers the estimator rejects, and
    the robot still reaches the goal."""
    out = tmp_path / "room.json"
    proc = _vservo(
        "run",
        "--scenario",
        "paper-exp1",
        "--set",
        'world.room="cluttered"',
        "--json",
        str(out),
        "--endpoint",
        f"tcp/127.0.0.1:{free_port()}",
        "--robot",
        "room",
    )
    assert proc.returncode == 0, proc.stdout + proc.stderr
    summary = json.loads(out.read_text())
    assert summary["converged"], summary
    pe = summary["final_pose_error"]
    assert abs(pe["x_m"]) < 0.01 and abs(pe["z_m"]) < 0.01 and abs(pe["theta_rad"]) < 0.01
    assert 0.3 < summary["inlier_ratio_min"] <= summary["inlier_ratio"] < 0.98, summary
