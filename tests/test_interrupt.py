"""Ctrl-C on every long command, as a terminal sends it (SIGINT to the whole process group):
within 10 s it stops every process it started, says so in one line, exits 130 and shows no
traceback; a campaign writes the trials it has done."""

from __future__ import annotations

import json
import os
import signal
from pathlib import Path

import pytest

from tests.conftest import REPO, VservoProcess, cmdline, free_port, wait_for

GOLDEN = REPO / "tests" / "data" / "golden.rrd"


def _endpoint() -> list[str]:
    return ["--endpoint", f"tcp/127.0.0.1:{free_port()}"]


# command → (arguments, how to know it is at work)
CASES: dict[str, tuple[list[str], tuple[str, str]]] = {
    "run": (
        ["run", "--max-iterations", "2000", "--set", "control.gain=0.05", *_endpoint()],
        ("running", "vservo.services.simulator"),
    ),
    "up": (["up", "--record", "up.rrd", *_endpoint()], ("said", "Ctrl-C stops it")),
    "replay": (
        ["replay", str(GOLDEN), "--realtime", *_endpoint()],
        ("running", "vservo.services.replay"),
    ),
    "view": (
        ["view", str(GOLDEN), "--web", "--web-port", str(free_port()), "--port", str(free_port())],
        ("said", "web viewer: http"),
    ),
    "bench loop": (["bench", "loop", *_endpoint()], ("running", "vservo.services.simulator")),
    "bench servo": (
        [
            "bench",
            "servo",
            "--scenarios",
            "paper-exp1",
            "--detectors",
            "surf",
            "--estimators",
            "prosac",
            "--json",
            "partial.json",
        ],
        ("running", "vservo.services.simulator"),
    ),
    "bench faults": (
        [
            "bench",
            "faults",
            "--services",
            "camera",
            "--modes",
            "realtime",
            "--out",
            "faults",
            "--json",
            "partial.json",
        ],
        ("running", "vservo.services.simulator"),
    ),
    "bench soak": (
        ["bench", "soak", "--minutes", "5", "--out", "soak", *_endpoint()],
        ("running", "vservo.services.simulator"),
    ),
    "bench robust": (["bench", "robust", "--trials", "200"], ("said", "scenes per cell")),
    "bench features": (["bench", "features"], ("said", "SURF kernels ready")),
    "bench matching": (["bench", "matching"], ("said", "pairs …")),
}


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CASES))
def test_ctrl_c_stops_the_command_and_everything_it_started(name: str, tmp_path: Path) -> None:
    args, (how, what) = CASES[name]
    cmd = VservoProcess(args, tmp_path)
    try:
        at_work = wait_for(lambda: getattr(cmd, how)(what) or cmd.proc.poll() is not None, 180)
        assert at_work and cmd.proc.poll() is None, cmd.told()
        code = cmd.ctrl_c()
    finally:
        if cmd.proc.poll() is None:
            os.killpg(cmd.proc.pid, signal.SIGKILL)
    told = cmd.told()
    assert code == 130, told
    assert "Traceback" not in told, told
    assert any("interrupted" in line for line in cmd.err), told
    if "--json" in args:  # what it had measured is written, marked as interrupted
        assert json.loads((tmp_path / args[args.index("--json") + 1]).read_text())["interrupted"]
    # Nothing it started is left: every descendant seen while it ran is gone.
    assert wait_for(lambda: not cmd.left(), 10.0), {p: cmdline(p) for p in cmd.left()}


@pytest.mark.slow
def test_ctrl_c_on_a_campaign_keeps_the_trials_done(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    cmd = VservoProcess(
        [
            "bench",
            "campaign",
            "--trials",
            "6",
            "--seed",
            "3",
            "--workers",
            "1",
            "--max-iterations",
            "80",
            "--out",
            str(tmp_path / "c"),
            "--json",
            str(out),
        ],
        tmp_path,
    )
    try:
        assert wait_for(lambda: cmd.said("1/6 runs done"), 300), cmd.told()
        assert wait_for(lambda: cmd.running("vservo.services.simulator"), 120), cmd.told()
        code = cmd.ctrl_c()
    finally:
        if cmd.proc.poll() is None:
            os.killpg(cmd.proc.pid, signal.SIGKILL)
    told = cmd.told()
    assert code == 130 and "Traceback" not in told, told
    result = json.loads(out.read_text())
    assert result["interrupted"] and result["runs_planned"] == 6, result
    assert 1 <= result["runs_done"] < 6
    assert len(result["configurations"]["default"]["trials"]) == result["runs_done"]
    assert wait_for(lambda: not cmd.left(), 10.0), {p: cmdline(p) for p in cmd.left()}
