"""The wheel as a user gets it: built from this repository, installed with its runtime
dependencies only (no test extras) into a clean virtual environment, and used from a folder
outside the repository — ``vservo run``, ``vservo replay --check``, ``vservo report`` and
``vservo up --profile`` with a packaged profile, stopped by Ctrl-C."""

from __future__ import annotations

import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import zipfile
from pathlib import Path

import pytest

from tests.conftest import REPO, free_port, wait_for

GOLDEN = REPO / "tests" / "data"


def _env() -> dict[str, str]:
    """The user's environment: nothing that points into the repository or its venv."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV"))}
    env["PATH"] = os.pathsep.join(
        p for p in env.get("PATH", "").split(os.pathsep) if not p.startswith(str(REPO))
    )
    return env


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The ``bin/`` of a clean venv with the wheel and its runtime dependencies."""
    where = tmp_path_factory.mktemp("wheel")
    build = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-v",
            "--no-deps",
            "-w",
            str(where / "dist"),
            str(REPO),
        ],
        capture_output=True,
        text=True,
        timeout=600,
        env=_env(),
        cwd=where,
    )
    assert build.returncode == 0, build.stdout + build.stderr
    told = build.stdout + build.stderr
    # setuptools (its output shown by -v) names every folder it would leave out
    assert "would be ignored" not in told and "absent from the `packages`" not in told, told
    (wheel,) = (where / "dist").glob("vservo-*.whl")
    names = set(zipfile.ZipFile(wheel).namelist())
    # One import package of its own, nothing else in site-packages but its metadata.
    (info,) = {n.split("/")[0] for n in names if n.split("/")[0].endswith(".dist-info")}
    assert {n.split("/")[0] for n in names} == {"vservo", info}, sorted(names)
    for tracked in subprocess.run(
        ["git", "ls-files", "shared", "services", "deploy"],
        cwd=REPO,
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split():
        assert f"vservo/{tracked}" in names, f"{tracked} is not in the wheel"
    assert "vservo/__init__.py" in names
    base = getattr(sys, "_base_executable", sys.executable)
    venv = where / "venv"
    subprocess.run([base, "-m", "venv", str(venv)], check=True, timeout=300, env=_env())
    pip = subprocess.run(
        # --no-compile: Python compiles what is imported when it is, not every module of every
        # dependency now (half of this install's time)
        [str(venv / "bin" / "python"), "-m", "pip", "install", "-q", "--no-compile", str(wheel)],
        capture_output=True,
        text=True,
        timeout=1800,
        env=_env(),
        cwd=where,
    )
    assert pip.returncode == 0, pip.stdout + pip.stderr
    return venv / "bin"


def _vservo(bin_dir: Path, cwd: Path, *args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(bin_dir / "vservo"), *args],
        capture_output=True,
        text=True,
        timeout=600,
        cwd=cwd,
        env=_env(),
        stdin=subprocess.DEVNULL,
    )


@pytest.mark.slow
def test_the_installed_wheel_runs_replays_reports_and_serves(
    installed: Path, tmp_path: Path
) -> None:
    work = tmp_path / "elsewhere"
    work.mkdir()
    for name in ("golden.toml", "golden.rrd"):
        shutil.copy(GOLDEN / name, work / name)
    # Nothing here is the repository's: the code comes from the venv's site-packages.
    where = subprocess.run(
        [
            str(installed / "python"),
            "-c",
            "import vservo.deploy, vservo.shared; print(vservo.deploy.__file__)",
        ],
        capture_output=True,
        text=True,
        cwd=work,
        env=_env(),
        check=True,
    ).stdout
    assert "site-packages" in where and str(REPO) not in where, where
    # The repository's folder names are not installed as packages of their own.
    for bare in ("shared", "services", "deploy"):
        found = subprocess.run(
            [
                str(installed / "python"),
                "-c",
                f"import importlib.util as u; print(u.find_spec({bare!r}))",
            ],
            capture_output=True,
            text=True,
            cwd=work,
            env=_env(),
            check=True,
        ).stdout.strip()
        assert found == "None", f"{bare}: {found}"

    run = _vservo(
        installed,
        work,
        "run",
        "--scenario",
        "golden.toml",
        "--json",
        "run.json",
        "--record",
        "run.rrd",
        "--endpoint",
        f"tcp/127.0.0.1:{free_port()}",
    )
    assert run.returncode in (0, 1), run.stdout + run.stderr  # 15 iterations: may not converge
    summary = json.loads((work / "run.json").read_text())
    assert summary["iterations"] == 15 and summary["restarts"] == dict.fromkeys(
        summary["restarts"], 0
    ), run.stdout + run.stderr

    check = _vservo(
        installed,
        work,
        "replay",
        "golden.rrd",
        "--check",
        "--endpoint",
        f"tcp/127.0.0.1:{free_port()}",
    )
    assert check.returncode == 0, check.stdout + check.stderr

    init = _vservo(installed, work, "init", "turtlebot", "robot.toml")  # a packaged template
    assert init.returncode == 0 and "MEASURE" in (work / "robot.toml").read_text(), init.stderr

    report = _vservo(installed, work, "report", "run.rrd", "--out", "report")
    assert report.returncode == 0, report.stdout + report.stderr
    assert (work / "report" / "summary.md").read_text().count("run") >= 1
    assert (work / "report" / "positioning_errors.png").stat().st_size > 10_000

    # A packaged profile by name; Ctrl-C stops the stack and exits 130.
    up = subprocess.Popen(
        [
            str(installed / "vservo"),
            "up",
            "--profile",
            "multihost",
            "--endpoint",
            f"tcp/127.0.0.1:{free_port()}",
            "--robot",
            "wheel",
            "--record",
            "up.rrd",
        ],
        cwd=work,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lambda: lines.extend(up.stdout or []), daemon=True)
    reader.start()
    try:
        assert wait_for(lambda: any(" up on " in x for x in lines), 180.0), "".join(lines)
    finally:
        up.send_signal(signal.SIGINT)
        code = up.wait(timeout=60)
        reader.join(timeout=10)
    assert code == 130, "".join(lines)
    assert (work / "up.rrd").exists()
