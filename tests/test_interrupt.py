"""Ctrl-C on every long command, as a terminal sends it (SIGINT to the whole process group):
within 10 s it stops every process it started, says so in one line, exits 130 and shows no
traceback; a campaign writes the trials it has done."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import pytest

from tests.conftest import REPO, free_port, wait_for

GOLDEN = REPO / "tests" / "data" / "golden.rrd"


def _children(pid: int) -> set[int]:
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


def _cmdline(pid: int) -> str:
    try:
        return Path(f"/proc/{pid}/cmdline").read_bytes().replace(b"\0", b" ").decode()
    except OSError:
        return ""


class Command:
    """``vservo ARGS`` in a process group of its own, as a terminal starts it; its output is
    collected and its descendants remembered while it runs."""

    def __init__(self, args: list[str], cwd: Path) -> None:
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.cli", *args],
            cwd=cwd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
            stdin=subprocess.DEVNULL, start_new_session=True,
            env=dict(os.environ, PYTHONUNBUFFERED="1", PYTHONPATH=str(REPO)),
        )  # fmt: skip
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
        kids = _children(self.proc.pid)
        self.seen |= kids
        return any(what in _cmdline(k) for k in kids)

    def said(self, text: str) -> bool:
        self.seen |= _children(self.proc.pid)
        return any(text in line for line in self.out + self.err)

    def ctrl_c(self) -> int:
        self.seen |= _children(self.proc.pid)
        os.killpg(self.proc.pid, signal.SIGINT)
        code = self.proc.wait(timeout=10.0)  # raises if it has not stopped within 10 s
        for t in self._readers:
            t.join(timeout=10.0)
        return code

    def left(self) -> set[int]:
        """The descendants seen that still run (a zombie is gone: it only waits for its
        parent to read its exit code)."""
        alive = set()
        for p in self.seen:
            try:
                state = Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0]
            except OSError:
                continue
            if state != "Z":
                alive.add(p)
        return alive

    def told(self) -> str:
        return "".join(self.out) + "".join(self.err)


def _endpoint() -> list[str]:
    return ["--endpoint", f"tcp/127.0.0.1:{free_port()}"]


# command → (arguments, how to know it is at work)
CASES: dict[str, tuple[list[str], tuple[str, str]]] = {
    "run": (["run", "--max-iterations", "2000", "--set", "control.gain=0.05", *_endpoint()],
            ("running", "services.simulator")),
    "up": (["up", "--record", "up.rrd", *_endpoint()], ("said", "Ctrl-C stops it")),
    "replay": (["replay", str(GOLDEN), "--realtime", *_endpoint()],
               ("running", "services.replay")),
    "view": (["view", str(GOLDEN), "--web", "--web-port", str(free_port()),
              "--port", str(free_port())], ("said", "web viewer: http")),
    "bench loop": (["bench", "loop", *_endpoint()], ("running", "services.simulator")),
    "bench servo": (["bench", "servo", "--scenarios", "paper-exp1", "--detectors", "surf",
                     "--estimators", "prosac", "--json", "partial.json"],
                    ("running", "services.simulator")),
    "bench faults": (["bench", "faults", "--services", "camera", "--modes", "realtime",
                      "--out", "faults", "--json", "partial.json"],
                     ("running", "services.simulator")),
    "bench soak": (["bench", "soak", "--minutes", "5", "--out", "soak", *_endpoint()],
                   ("running", "services.simulator")),
    "bench robust": (["bench", "robust", "--trials", "200"], ("said", "scenes per cell")),
    "bench features": (["bench", "features"], ("said", "SURF kernels ready")),
    "bench matching": (["bench", "matching"], ("said", "pairs …")),
}  # fmt: skip


@pytest.mark.slow
@pytest.mark.parametrize("name", list(CASES))
def test_ctrl_c_stops_the_command_and_everything_it_started(name: str, tmp_path: Path) -> None:
    args, (how, what) = CASES[name]
    cmd = Command(args, tmp_path)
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
    assert wait_for(lambda: not cmd.left(), 10.0), {p: _cmdline(p) for p in cmd.left()}


@pytest.mark.slow
def test_ctrl_c_on_a_campaign_keeps_the_trials_done(tmp_path: Path) -> None:
    out = tmp_path / "c.json"
    cmd = Command(
        ["bench", "campaign", "--trials", "6", "--seed", "3", "--workers", "1",
         "--max-iterations", "80", "--out", str(tmp_path / "c"), "--json", str(out)],
        tmp_path,
    )  # fmt: skip
    try:
        assert wait_for(lambda: cmd.said("1/6 runs done"), 300), cmd.told()
        assert wait_for(lambda: cmd.running("services.simulator"), 120), cmd.told()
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
    assert wait_for(lambda: not cmd.left(), 10.0), {p: _cmdline(p) for p in cmd.left()}
