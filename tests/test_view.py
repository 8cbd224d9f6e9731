"""``vservo view --web`` in a real browser: Debian's Chromium, driven by Playwright through
its executable path (no browser download), loads the web viewer on the golden recording; the
test polls until the camera image and the feature-error plot are drawn."""

from __future__ import annotations

import shutil
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import free_port
from vservo.deploy.view import wait_listening

REPO = Path(__file__).resolve().parents[1]
GOLDEN = REPO / "tests" / "data" / "golden.rrd"
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


def _orange(img: np.ndarray) -> int:
    """Pixels of the astronaut's orange suit (BGR in, hue 3–18 of OpenCV's 0–180, saturated;
    the target outline is yellow, hue ≈ 25, and stays out)."""
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    hue, sat, val = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    return int(np.count_nonzero((hue >= 3) & (hue <= 18) & (sat > 110) & (val > 70)))


def _coloured(img: np.ndarray) -> int:
    """Saturated pixels: plot lines and legend swatches on the white panel."""
    hsv = cv2.cvtColor(img, cv2.COLOR_BGR2HSV)
    return int(np.count_nonzero((hsv[..., 1] > 90) & (hsv[..., 2] > 60)))


def _camera_px(shot: np.ndarray) -> int:
    """Orange pixels where the default blueprint puts the camera view (top left)."""
    h, w = shot.shape[:2]
    return _orange(shot[int(0.06 * h) : int(0.5 * h), int(0.15 * w) : int(0.52 * w)])


def _plot_px(shot: np.ndarray) -> int:
    """Coloured pixels where it puts the feature-error plot (top of the right column)."""
    h, w = shot.shape[:2]
    return _coloured(shot[int(0.07 * h) : int(0.22 * h), int(0.53 * w) : int(0.77 * w)])


def _watch(url: str, drawn: Callable[[np.ndarray], bool], timeout: float = 120.0) -> np.ndarray:
    """Open ``url`` in headless Chromium and screenshot it every 2 s until ``drawn(shot)`` or
    ``timeout``; the last screenshot (BGR)."""
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(
            executable_path=CHROMIUM,
            headless=True,
            args=["--no-sandbox", "--use-angle=swiftshader", "--enable-unsafe-swiftshader"],
        )
        page = browser.new_page(viewport={"width": 1280, "height": 800})
        page.goto(url)
        deadline = time.monotonic() + timeout
        shot: np.ndarray = np.zeros((1, 1, 3), np.uint8)
        while time.monotonic() < deadline:
            # The software-rendered viewer can take long to draw a frame on a loaded machine.
            png = page.screenshot(timeout=90_000)
            decoded = cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR)
            if decoded is None:
                continue
            shot = decoded
            if drawn(shot):
                break
            time.sleep(2.0)
        browser.close()
    return shot


@pytest.mark.slow
@pytest.mark.skipif(
    CHROMIUM is None, reason="no Chromium on this machine (Debian package chromium)"
)
def test_web_viewer_draws_the_camera_image_and_the_error_plot(tmp_path: Path) -> None:
    web_port, grpc_port = free_port(), free_port()
    viewer = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vservo.deploy.cli",
            "view",
            str(GOLDEN),
            "--web",
            "--web-port",
            str(web_port),
            "--port",
            str(grpc_port),
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    try:
        assert viewer.stdout is not None
        line = viewer.stdout.readline()
        assert line.startswith("web viewer: http://127.0.0.1:"), line
        url = line.split()[2]
        assert wait_listening(web_port, 30.0) and wait_listening(grpc_port, 30.0)
        shot = _watch(url, lambda s: _camera_px(s) > 3000 and _plot_px(s) > 150)
        camera, plot = _camera_px(shot), _plot_px(shot)
        cv2.imwrite(str(tmp_path / "viewer.png"), shot)
        assert camera > 3000, f"camera image not drawn ({camera} orange px), see {tmp_path}"
        assert plot > 150, f"error plot not drawn ({plot} coloured px), see {tmp_path}"
    finally:
        viewer.terminate()
        try:
            viewer.wait(timeout=15)
        except subprocess.TimeoutExpired:
            viewer.kill()


@pytest.mark.slow
@pytest.mark.skipif(
    CHROMIUM is None, reason="no Chromium on this machine (Debian package chromium)"
)
def test_run_view_streams_live_to_the_web_viewer(tmp_path: Path) -> None:
    import os
    import signal

    env = {k: v for k, v in os.environ.items() if k not in ("DISPLAY", "WAYLAND_DISPLAY")}
    run = subprocess.run(
        [
            sys.executable,
            "-m",
            "vservo.deploy.cli",
            "run",
            "--view",
            "--scenario",
            str(REPO / "tests" / "data" / "golden.toml"),
            "--max-iterations",
            "5",
            "--record",
            str(tmp_path / "live.rrd"),
            "--endpoint",
            f"tcp/127.0.0.1:{free_port()}",
        ],
        cwd=REPO,
        capture_output=True,
        text=True,
        timeout=240,
        env=env,
        stdin=subprocess.DEVNULL,
    )
    first = run.stdout.splitlines()[0] if run.stdout else ""
    assert first.startswith("live web viewer: http://127.0.0.1:"), run.stdout + run.stderr
    url = first.split()[3]
    pid = int(first.rsplit("pid ", 1)[1].rstrip(")"))
    try:
        assert (tmp_path / "live.rrd").exists()  # the file is written as well
        camera = _camera_px(_watch(url, lambda s: _camera_px(s) > 3000))
        assert camera > 3000, f"the streamed camera image was not drawn ({camera} orange px)"
    finally:
        os.kill(pid, signal.SIGTERM)  # the live viewer outlives the run by design
