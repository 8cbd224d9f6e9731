"""Campaigns as Dask tasks: on a real cluster (a scheduler and two workers started with Dask's
own command line, on loopback) the results equal this machine's for the same seed, even when
a worker is killed in the middle of a trial; ``--resume`` after the client was SIGKILLed
finishes the campaign without redoing or losing a run. Short trials (a few iterations, none
converges): what is compared is every number a run reports, not whether it converged."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from functools import partial
from pathlib import Path
from typing import Any

import pytest

from tests.conftest import (
    VservoProcess,
    alive,
    cmdline,
    descendants,
    free_port,
    vservo,
    wait_for,
)

SEED, ITERATIONS = 11, "12"
COMPARED = (
    "converged",
    "cause",
    "iterations",
    "final_feature_error_px",
    "final_pose_error",
    "lost_frames",
    "path_length_m",
    "straight_line_m",
    "min_target_in_view",
    "mismatches",
    "inlier_ratio",
    "inlier_ratio_min",
)


_vservo = partial(vservo, timeout=600)


def _results(path: Path) -> dict[tuple[int, str], dict[str, Any]]:
    """A campaign's runs from its --json file, by (trial, configuration)."""
    out = {}
    for c in json.loads(path.read_text())["configurations"].values():
        for row in c["trials"]:
            assert row["cause"] != "stack", row  # every stack ran to the end
            out[row["trial"], row["config"]] = {k: row[k] for k in COMPARED}
    return out


# Its tests share a costly module fixture: one worker runs them all (`make test`, xdist).
pytestmark = pytest.mark.xdist_group("test_cluster")


@pytest.fixture(scope="module")
def local(tmp_path_factory: pytest.TempPathFactory) -> dict[tuple[int, str], dict[str, Any]]:
    """Six trials on this machine (Dask in this process), the reference."""
    d = tmp_path_factory.mktemp("local")
    r = _vservo(
        "bench",
        "campaign",
        "--trials",
        "6",
        "--seed",
        str(SEED),
        "--workers",
        "2",
        "--max-iterations",
        ITERATIONS,
        "--out",
        str(d / "c"),
        "--json",
        str(d / "c.json"),
    )
    assert r.returncode == 0, r.stdout + r.stderr
    assert "runs per hour on this machine" in r.stdout
    assert not (d / "c" / ".running").exists()
    return _results(d / "c.json")


class Cluster:
    """``dask scheduler`` and two ``dask worker`` processes (one thread each), each in a
    process group of its own, their output in files."""

    def __init__(self, folder: Path) -> None:
        self.address = f"tcp://127.0.0.1:{free_port()}"
        self.folder = folder
        self.procs: list[subprocess.Popen[bytes]] = []
        port = self.address.rsplit(":", 1)[1]
        self._start("scheduler", "--host", "127.0.0.1", "--port", port, "--no-dashboard")
        self.workers = [
            self._start(
                "worker",
                self.address,
                "--nthreads",
                "1",
                "--nworkers",
                "1",
                "--host",
                "127.0.0.1",
                "--no-dashboard",
                "--name",
                f"w{i}",
                log=f"worker{i}",
            )
            for i in range(2)
        ]

    def _start(self, *args: str, log: str | None = None) -> subprocess.Popen[bytes]:
        out = open(self.folder / f"{log or args[0]}.log", "wb")  # noqa: SIM115 - kept open
        proc = subprocess.Popen(
            [str(Path(sys.executable).parent / "dask"), *args],
            cwd=self.folder,
            stdout=out,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            start_new_session=True,
        )
        self.procs.append(proc)
        return proc

    def log(self, name: str) -> str:
        return (self.folder / f"{name}.log").read_text(errors="replace")

    def ready(self) -> bool:
        return all("Registered to" in self.log(f"worker{i}") for i in range(2))

    def stop(self) -> None:
        for proc in self.procs:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGTERM)
        for proc in self.procs:
            try:
                proc.wait(timeout=20)
            except subprocess.TimeoutExpired:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[Cluster]:
    c = Cluster(tmp_path)
    try:
        assert wait_for(c.ready, 120), c.log("scheduler") + c.log("worker0") + c.log("worker1")
        yield c
    finally:
        c.stop()


def _trial_processes(pid: int) -> list[int]:
    return [p for p in descendants(pid) if "vservo.deploy.bench.campaign" in cmdline(p)]


@pytest.mark.slow
def test_a_cluster_gives_the_local_results_though_a_worker_is_killed(
    cluster: Cluster, local: dict[tuple[int, str], dict[str, Any]], tmp_path: Path
) -> None:
    out = tmp_path / "c"
    campaign = VservoProcess(
        [
            "bench",
            "campaign",
            "--trials",
            "6",
            "--seed",
            str(SEED),
            "--max-iterations",
            ITERATIONS,
            "--scheduler",
            cluster.address,
            "--files",
            "client",
            "--keep",
            "all",
            "--out",
            str(out),
            "--json",
            str(tmp_path / "c.json"),
        ],
        tmp_path,
    )
    try:
        # A trial's stack at work on worker 0: kill that worker's process (its nanny starts
        # another), as an out-of-memory killer or a crash would.
        def stack_on_worker0() -> list[int]:
            simulator = "vservo.services.simulator"
            return [
                t
                for t in _trial_processes(cluster.workers[0].pid)
                if any(simulator in cmdline(p) for p in descendants(t))
            ]

        trials = wait_for(stack_on_worker0, 300)
        assert trials, campaign.told() + cluster.log("worker0")
        worker = int(Path(f"/proc/{trials[0]}/stat").read_text().rsplit(")", 1)[1].split()[1])
        stack = descendants(worker)
        assert any("vservo.services.features" in cmdline(p) for p in stack), stack
        os.kill(worker, signal.SIGKILL)
        killed = time.monotonic()
        assert wait_for(lambda: not alive(stack), 30), {p: cmdline(p) for p in alive(stack)}
        print(f"the killed worker's stack was gone {time.monotonic() - killed:.1f} s after")
        code = campaign.proc.wait(timeout=600)
    finally:
        if campaign.proc.poll() is None:
            os.killpg(campaign.proc.pid, signal.SIGKILL)
    told = campaign.told()
    print(told)
    assert code == 0, told + cluster.log("worker0") + cluster.log("worker1")
    assert _results(tmp_path / "c.json") == local
    # Files came back to the client: every run's recording, log and result.
    for k in range(6):
        for suffix in (".rrd", ".log", ".json"):
            assert (out / f"trial-{k}-default{suffix}").stat().st_size > 0
    assert "[features] INFO vservo.features: ready" in (out / "trial-0-default.log").read_text()


@pytest.mark.slow
def test_resume_after_the_client_was_killed_redoes_and_loses_nothing(
    local: dict[tuple[int, str], dict[str, Any]], tmp_path: Path
) -> None:
    out = tmp_path / "c"
    args = [
        "bench",
        "campaign",
        "--trials",
        "4",
        "--seed",
        str(SEED),
        "--workers",
        "2",
        "--max-iterations",
        ITERATIONS,
        "--out",
        str(out),
    ]
    first = VservoProcess(args, tmp_path)
    try:
        assert wait_for(lambda: first.said("1/4 runs done"), 300), first.told()
        assert wait_for(lambda: first.running("vservo.services.simulator"), 120), first.told()
        first.seen |= descendants(first.proc.pid)
        os.kill(first.proc.pid, signal.SIGKILL)  # the client alone, as kill -9 does
        first.proc.wait(timeout=10)
    finally:
        if first.proc.poll() is None:
            os.killpg(first.proc.pid, signal.SIGKILL)
    # Its trials stop their stacks: nothing it started is left.
    assert wait_for(lambda: not first.left(), 30), {p: cmdline(p) for p in first.left()}
    done = {p.name: (p.read_bytes(), p.stat().st_mtime_ns) for p in out.glob("trial-*.json")}
    assert 1 <= len(done) < 4, done
    # A run whose stack failed is no result: resuming runs it again.
    failed = next(
        out / f"trial-{k}-default.json" for k in range(4) if f"trial-{k}-default.json" not in done
    )
    stack = {
        "trial": int(failed.name.split("-")[1]),
        "config": "default",
        "converged": False,
        "cause": "stack",
        "error": "the stack did not start",
    }
    failed.write_text(json.dumps(stack))

    again = _vservo(*args, "--resume", "--json", str(tmp_path / "c.json"))
    assert again.returncode == 0, again.stdout + again.stderr
    assert f"{len(done)} run(s) done already, {4 - len(done)} to run" in again.stdout
    result = json.loads((tmp_path / "c.json").read_text())
    assert result["runs_resumed"] == len(done) and result["runs_done"] == 4
    assert _results(tmp_path / "c.json") == {k: v for k, v in local.items() if k[0] < 4}
    for name, (data, mtime) in done.items():  # not run again
        assert (out / name).read_bytes() == data and (out / name).stat().st_mtime_ns == mtime
    assert not (out / ".running").exists()
    # Another seed in the same folder: refused, saying why.
    other = _vservo(
        "bench", "campaign", "--trials", "4", "--seed", "12", "--out", str(out), "--resume"
    )
    assert other.returncode == 2 and "--seed 11" in other.stderr, other.stderr


@pytest.mark.slow
def test_a_scheduler_that_does_not_answer_and_a_folder_without_a_campaign_are_refused(
    tmp_path: Path,
) -> None:
    nobody = f"tcp://127.0.0.1:{free_port()}"
    r = _vservo(
        "bench", "campaign", "--trials", "1", "--scheduler", nobody, "--out", str(tmp_path / "c")
    )
    assert r.returncode == 2 and f"--scheduler {nobody}: no Dask scheduler answered" in r.stderr
    assert "Traceback" not in r.stderr, r.stderr
    r = _vservo(
        "bench", "campaign", "--trials", "1", "--scheduler", nobody, "--out", str(tmp_path / "c")
    )
    assert "no Dask scheduler answered" in r.stderr, r.stderr  # not: the folder is taken
    r = _vservo("bench", "campaign", "--trials", "1", "--resume", "--out", str(tmp_path / "d"))
    assert r.returncode == 2 and "holds no campaign" in r.stderr, r.stderr
