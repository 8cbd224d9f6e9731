"""``vservo bench loop`` end to end, as a user runs it: lockstep, then real time with the CPU
wake-up latency request and without it, each with its latency, skipped frames, start-up, CPU
per frame and idle CPU, printed and saved."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from tests.conftest import free_port, vservo

SERVICES = {"camera", "features", "controller", "simulator", "recorder", "hub"}


@pytest.mark.slow
def test_bench_loop_reports_latency_cpu_idle_and_start_up_with_and_without_the_request(
    tmp_path: Path,
) -> None:
    out = tmp_path / "loop.json"
    r = vservo(
        "bench",
        "loop",
        "--iterations",
        "5",
        "--seconds",
        "3",
        "--idle-seconds",
        "2",
        "--rate-hz",
        "30",
        "--json",
        str(out),
        "--robot",
        "loopbench",
        "--endpoint",
        f"tcp/127.0.0.1:{free_port()}",
        cwd=tmp_path,  # its throwaway recordings go to runs/ here
        timeout=600,
    )
    assert r.returncode == 0, r.stdout + r.stderr
    for row in (
        "image→command (ms)",
        "frames skipped",
        "start-up to command (s)",
        "CPU ms per frame:",
        "idle, % of a core:",
        "request held",
        "no request",
    ):
        assert row in r.stdout, r.stdout
    result = json.loads(out.read_text())
    assert result["rate_hz"] == 30 and result["lockstep"]["iterations"] == 5
    for variant in ("held", "none"):
        rt = result["realtime"][variant]
        (run,) = result["realtime_runs"][variant]
        assert rt["runs"] == 1 and run["rate_hz"] == 30
        assert run["frames"] >= 30 and run["commands"] > 0  # ≥ 1 s at 30 Hz, and commands
        assert run["image_to_command_ms"]["median"] > 0 and run["startup_s"] > 0
        assert run["features_skipped"] >= 0
        cpu = run["cpu_ms_per_frame"]
        assert set(cpu) == SERVICES | {"total"}
        assert all(cpu[name] > 0 for name in SERVICES), cpu  # every process works per frame
        assert cpu["total"] == pytest.approx(sum(cpu[name] for name in SERVICES))
        assert set(run["idle_cpu_pct"]) == SERVICES
        assert all(v >= 0 for v in run["idle_cpu_pct"].values())
    assert result["realtime"]["none"]["cpu_latency"] == [
        "not requested (stack files: cpu_latency_us = -1)"
    ]
