"""Faults: every service SIGKILLed in the middle of a run, in lockstep and in real time — the
supervisor restarts it, the robot holds still meanwhile, the run converges and counts the
restart; a recorder killed mid-run leaves a recording in parts that report and replay read.
Each case is one ``vservo bench faults`` (deploy/bench/faults.py) with real processes."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import free_port, vservo
from vservo.shared.keys import SERVICES
from vservo.shared.recording import read_run

IN_LOOP = ("camera", "features", "controller", "simulator")


@pytest.mark.slow
@pytest.mark.parametrize("mode", ["lockstep", "realtime"])
@pytest.mark.parametrize("service", SERVICES)
def test_a_service_killed_mid_run_is_restarted_and_the_run_converges(
    service: str, mode: str, tmp_path: Path
) -> None:
    out = tmp_path / "faults.json"
    # The recorder's new segment needs a stretch of run after its restart: a slower approach.
    # The recorder's hang is run on a slower approach, so that it falls mid-run; with room
    # to converge after it (a loaded machine's real-time loop drops stale commands).
    slower = ["--set", "control.gain=0.4", "--set", "run.max_iterations=900"]
    slower = slower if service == "recorder" else []
    r = vservo(
        "bench",
        "faults",
        "--services",
        service,
        "--modes",
        mode,
        "--kill-frame",
        "15",
        "--out",
        str(tmp_path),
        "--json",
        str(out),
        *slower,
    )
    told = r.stdout + r.stderr
    assert r.returncode == 0, told
    (row,) = json.loads(out.read_text())["rows"]
    print(told)  # the measured times, shown by pytest -s / on failure
    assert row["killed"] and row["kill_frame"] >= 15, told
    assert row["converged"], told
    assert row["restarts"] == {n: int(n == service) for n in SERVICES}, told
    assert row["downtime_s"] is not None, "the supervisor never reported it ready again"
    if service in IN_LOOP:
        # Lockstep: at most the tick in flight at the kill; real time: at rest (zero twist)
        # from the stale-command timeout on, until the service was back.
        assert row["held_still"], told
    else:
        # The recorder is not in the loop: killed, the run goes on, the recording in parts.
        rec = Path(row["recording"])
        run = read_run(rec)
        assert run.paths[0] == rec and len(run.paths) >= 2, run.paths
        assert 0 in run.frames and max(run.frames) >= row["iterations"] - 2
        rep = vservo("report", str(rec), "--out", str(tmp_path / "report"))
        assert rep.returncode == 0, rep.stdout + rep.stderr
        if mode == "lockstep":
            # Every recorded frame, in both parts, is recomputed to the same command.
            chk = vservo(
                "replay",
                str(rec),
                "--check",
                "--endpoint",
                f"tcp/127.0.0.1:{free_port()}",
                "--robot",
                f"rp{mode}",
            )
            assert chk.returncode == 0, chk.stdout + chk.stderr


@pytest.mark.slow
@pytest.mark.parametrize("service", SERVICES)
def test_a_hung_service_is_found_by_the_watchdog_and_restarted(
    service: str, tmp_path: Path
) -> None:
    """SIGSTOP: the process stays, its liveliness token with it for a while, and nothing it
    does can report the hang; the supervisor's watchdog sees the heartbeat stop, kills it
    and restarts it, the robot is at rest meanwhile and the run converges."""
    out = tmp_path / "faults.json"
    # The recorder's hang is run on a slower approach, so that it falls mid-run; with room
    # to converge after it (a loaded machine's real-time loop drops stale commands).
    slower = ["--set", "control.gain=0.4", "--set", "run.max_iterations=900"]
    slower = slower if service == "recorder" else []
    r = vservo(
        "bench",
        "faults",
        "--services",
        service,
        "--modes",
        "realtime",
        "--faults",
        "hang",
        "--kill-frame",
        "15",
        "--out",
        str(tmp_path),
        "--json",
        str(out),
        *slower,
    )
    told = r.stdout + r.stderr
    assert r.returncode == 0, told
    (row,) = json.loads(out.read_text())["rows"]
    print(told)
    assert row["fault"] == "hang" and row["killed"], told
    assert row["converged"], told
    assert row["restarts"] == {n: int(n == service) for n in SERVICES}, told
    assert row["restart_reason"] and row["restart_reason"].startswith("hung: "), row
    if service in IN_LOOP:
        assert row["held_still"], told
