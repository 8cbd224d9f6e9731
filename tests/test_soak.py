"""``vservo bench soak``, briefly: the real-time stack with the camera ticking at 30 Hz, watched
window by window. Memory growth and latency are measured, not asserted (they are the
benchmark's numbers); what must hold on any machine is asserted: every service stays up,
every window has each service's memory and inbox gauges, and no inbox holds more than its
depth — latest-wins stages hold at most one frame."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO, free_port
from vservo.shared.keys import SERVICES


@pytest.mark.slow
def test_a_short_soak_reports_memory_queues_and_latency(tmp_path: Path) -> None:
    out = tmp_path / "soak.json"
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "vservo.deploy.cli",
            "bench",
            "soak",
            "--minutes",
            "0.5",
            "--window-s",
            "10",
            "--endpoint",
            f"tcp/127.0.0.1:{free_port()}",
            "--out",
            str(tmp_path),
            "--json",
            str(out),
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=300,
        stdin=subprocess.DEVNULL,
    )
    told = r.stdout + r.stderr
    assert r.returncode == 0, told
    assert "RSS growth after the first window" in r.stdout and "p99 ms" in r.stdout, told
    result = json.loads(out.read_text())
    assert result["failure"] is None
    windows = result["windows"]
    assert len(windows) == 3, told
    for w in windows:
        assert set(w["rss_mb"]) == set(SERVICES) and all(w["rss_mb"].values()), w
        assert w["restarts"] == 0
        # Latest wins: the camera and the features stage hold at most the newest message;
        # the FIFOs of the controller (depth 8), simulator (16) and recorder (512) stay
        # within theirs.
        assert w["queued"]["camera"] <= 1 and w["queued"]["features"] <= 1, w
        assert w["queued"]["controller"] <= 8 and w["queued"]["simulator"] <= 16, w
        assert w["queued"]["recorder"] <= 512, w
    assert sum(w["frames"]["features"] for w in windows) > 0
    # Latency: image→command of the frames commanded in each window, ordered percentiles.
    timed = [w["latency_ms"] for w in windows if w["latency_ms"]["median"] is not None]
    assert len(timed) >= 2, windows
    for lat in timed:
        assert 0.0 < lat["median"] <= lat["p90"] <= lat["p99"], lat
    # Memory: each service's resident set as the kernel counts it (a Python process with
    # numpy loaded holds tens of MB), and the growth is the one of those figures, first
    # window to last.
    for w in windows:
        assert all(10.0 < mb < 4096.0 for mb in w["rss_mb"].values()), w["rss_mb"]
    growth = result["rss_growth_pct"]
    assert set(growth) == set(SERVICES)
    for name, pct in growth.items():
        first, last = windows[0]["rss_mb"][name], windows[-1]["rss_mb"][name]
        assert pct == pytest.approx(100.0 * (last - first) / first), name
    assert not list(tmp_path.glob("soak*.rrd"))  # the throwaway recording is gone
