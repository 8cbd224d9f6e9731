"""Recordings read back, replayed through today's pipeline, reported; the golden run in
tests/data/ guards behaviour (regenerate it with the command in tests/data/README.md)."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import PINHOLE, REPO, free_port, vservo, wait_for
from vservo.shared.config import scenario_from_toml
from vservo.shared.recording import RecordingError, read_run

GOLDEN = REPO / "tests" / "data" / "golden.rrd"
GOLDEN_SCENARIO = REPO / "tests" / "data" / "golden.toml"


def _endpoint() -> list[str]:
    return ["--endpoint", f"tcp/127.0.0.1:{free_port()}", "--robot", f"rec{os.getpid()}"]


def test_the_golden_recording_reads_back_whole() -> None:
    run = read_run(GOLDEN)
    assert run.frames == list(range(15)) and not run.truncated
    assert run.reference is not None and run.reference.shape == (240, 320, 3)
    assert all(img.shape == (240, 320, 3) and img.dtype == np.uint8 for img in run.images.values())
    assert run.scenario_toml is not None
    assert scenario_from_toml(run.scenario_toml).name == "golden-paper-exp1"
    for name in ("command/vx_mps", "pose/x_m", "servo/mean_px", "estimator/hypotheses"):
        frames, values = run.signal(name)
        assert len(frames) >= 15 and np.all(np.isfinite(values)), name
    # The run was heading home: the lateral error shrank from the start's 11 cm.
    x = run.signal("pose/x_m")[1]
    assert x[0] == pytest.approx(0.11) and 0 < x[-1] < 0.05


def test_cut_short_corrupt_foreign_and_missing_files(tmp_path: Path) -> None:
    data = GOLDEN.read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[: len(data) // 2])
    run = read_run(cut)
    assert run.truncated == [cut] and 0 < len(run.frames) < 15
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"not a recording at all")
    with pytest.raises(RecordingError, match="not a rerun recording"):
        read_run(junk)
    with pytest.raises(RecordingError, match="no such file"):
        read_run(tmp_path / "missing.rrd")
    old = tmp_path / "old.rrd"
    old.write_bytes(data[:5] + bytes([40]) + data[6:])  # header says rerun 0.40
    with pytest.raises(RecordingError, match=r"written by rerun 0\.40"):
        read_run(old)
    garbled = tmp_path / "garbled.rrd"
    garbled.write_bytes(data[:12] + bytes(len(data) - 12))
    with pytest.raises(RecordingError, match="corrupt|no frames"):
        read_run(garbled)


@pytest.mark.slow
def test_replay_check_reproduces_the_golden_run(tmp_path: Path) -> None:
    out = tmp_path / "check.json"
    again = tmp_path / "again.rrd"
    r = vservo(
        "replay", str(GOLDEN), "--check", "--json", str(out), "--record", str(again), *_endpoint()
    )
    assert r.returncode == 0, r.stdout + r.stderr
    result = json.loads(out.read_text())["recordings"][0]
    assert result["result"] == "pass" and result["recomputed"] == 15 and not result["missing"]
    assert set(result["signals"]) >= {"command/vx_mps", "servo/mean_px", "servo/error_norm"}
    # Record → replay gives the same commands back, bit for bit, with the same code and
    # libraries. (The golden run was recorded by an older build: another numpy or CPU may
    # round its last bit differently, which is what --check's tolerance is for.)
    twice = tmp_path / "twice.rrd"
    r = vservo("replay", str(again), "--check", "--record", str(twice), *_endpoint())
    assert r.returncode == 0, r.stdout + r.stderr
    a, b = read_run(again), read_run(twice)
    for name in ("command/vx_mps", "command/vz_mps", "command/wy_rps", "servo/mean_px"):
        fa, va = a.signal(name)
        fb, vb = b.signal(name)
        common = np.intersect1d(fa, fb)
        assert len(common) >= 15, (name, fa, fb)
        np.testing.assert_array_equal(va[np.isin(fa, common)], vb[np.isin(fb, common)])


def _rewrite(
    path: Path,
    *,
    scenario: str | None = None,
    command_scale: float = 1.0,
    meta: dict[str, object] | None = None,
) -> Path:
    """The golden run written anew at ``path`` through rerun: its scenario replaced, its
    commands scaled, its ``meta/recording`` replaced (``{}``: none, a layout-1 recording)."""
    import rerun as rr

    golden = read_run(GOLDEN)
    rec = rr.RecordingStream("vservo", recording_id=path.stem)
    rec.save(str(path))
    rec.log("scenario", rr.TextDocument(scenario or golden.scenario_toml or ""), static=True)
    fields = golden.meta if meta is None else meta
    if fields:
        rec.log("meta/recording", rr.AnyValues(**fields), static=True)
    rec.log("reference/image", rr.Image(golden.reference), static=True)
    for f in golden.frames:
        rec.set_time("frame", sequence=f)
        rec.set_time("sim_time", duration=golden.stamps[f])
        rec.log("camera/image", rr.Image(golden.images[f]))
        for name, values in golden.series.items():
            if f in values:
                scale = command_scale if name.startswith("command/") else 1.0
                rec.log(name, rr.Scalars(values[f] * scale))
    rec.flush(timeout_sec=10.0)
    rec.disconnect()
    return path


def test_a_suite_is_the_recordings_its_paths_name(tmp_path: Path) -> None:
    """Folders are searched (sorted, nested too); a run's later segments go with its first;
    a campaign's unfinished runs (.running/) are not baselines; a missing path or an empty
    folder is an error naming it."""
    from vservo.deploy.replay import recordings_in

    for name in ("b.rrd", "a.rrd", "a.part1.rrd", "sub/c.rrd", ".running/d.rrd", "notes.txt"):
        (tmp_path / name).parent.mkdir(parents=True, exist_ok=True)
        (tmp_path / name).write_bytes(b"")
    assert recordings_in([str(tmp_path), str(tmp_path / "b.rrd")]) == [
        tmp_path / "a.rrd",
        tmp_path / "b.rrd",
        tmp_path / "sub" / "c.rrd",
    ]
    with pytest.raises(ValueError, match="no such file or folder"):
        recordings_in([str(tmp_path / "nowhere")])
    (tmp_path / "empty").mkdir()
    with pytest.raises(ValueError, match="no .rrd recording in this folder"):
        recordings_in([str(tmp_path / "empty")])


def test_stamps_read_back_exactly_as_the_frames_carried_them(tmp_path: Path) -> None:
    """The law's dt comes from the frames' stamps, so a replay must send the very floats the
    live frames carried: 0.1·3 is 0.30000000000000004, which the whole-nanosecond sim_time
    timeline would give back as 0.3 (and a replayed unicycle command 1 ulp off)."""
    from vservo.deploy.catalogue import load_scenario
    from vservo.shared.messages import Image
    from vservo.shared.recording.writer import RunRecording

    sc = load_scenario("paper-exp1")
    rec = RunRecording(tmp_path / "stamps.rrd", "stamps", sc)
    pixels = np.zeros((sc.camera.height, sc.camera.width, 3), np.uint8)
    stamps = [0.1 * k for k in range(6)] + [1734567890.123456789]
    for k, stamp in enumerate(stamps):
        rec.log(Image(seq=k, stamp=stamp, pose=np.zeros(3), pixels=pixels, **PINHOLE))
    rec.close()
    run = read_run(tmp_path / "stamps.rrd")
    assert 0.1 * 3 != 0.3 and [run.stamps[k] for k in range(len(stamps))] == stamps
    assert run.state(3, "lockstep", sc.run.dt_s).stamp == 0.1 * 3


def test_the_golden_recording_says_what_wrote_it() -> None:
    run = read_run(GOLDEN)
    assert run.format == 2 and run.meta["mode"] == "lockstep" and run.meta["images"] == "png"
    assert run.format_error() is None and run.inexact_images() is None
    assert run.replay_frames("lockstep") == run.commanded == run.frames


def test_check_refuses_a_recording_it_would_misread(tmp_path: Path) -> None:
    """A recording of the layout before (no ``meta/recording``) and one whose images the
    recorder re-encoded as JPEG: refused with the reason and the way out, exit 2, nothing
    replayed."""
    old = _rewrite(tmp_path / "old.rrd", meta={})
    r = vservo("replay", str(old), "--check", "--json", str(tmp_path / "old.json"), *_endpoint())
    assert r.returncode == 2, r.stdout + r.stderr
    assert "recording layout 1" in r.stderr and "reads layout 2" in r.stderr
    result = json.loads((tmp_path / "old.json").read_text())["recordings"][0]
    assert result["result"] == "refused" and result["frames"] == 0
    lossy = _rewrite(
        tmp_path / "lossy.rrd",
        meta={
            "format": 2,
            "vservo": "0.2.0",
            "mode": "realtime",
            "images": "jpeg",
            "bus_encoding": "raw",
        },
    )
    r = vservo("replay", str(lossy), "--check", *_endpoint())
    assert r.returncode == 2 and 'camera.encoding = "jpeg"' in r.stderr, r.stdout + r.stderr
    assert 'recording.images = "png"' in r.stderr


def test_the_side_by_side_view_shows_where_two_runs_part(tmp_path: Path) -> None:
    """``vservo view BASE OTHER --save``: one recording with both runs and their deviation
    curves, read back with rerun's own reader; the runs part at the command, frame 0."""
    from rerun.chunk import RrdReader

    other = _rewrite(tmp_path / "other.rrd", command_scale=2.0)
    out = tmp_path / "cmp.rrd"
    r = vservo("view", str(GOLDEN), str(other), "--save", str(out))
    assert r.returncode == 0, r.stdout + r.stderr
    assert "command     parts at frame 0" in r.stdout and "error" not in r.stdout
    entities: dict[str, dict[int, float]] = {}
    for chunk in RrdReader(out).stream().to_chunks():
        batch = chunk.to_record_batch()
        if "Scalars:scalars" in batch.schema.names and "frame" in batch.schema.names:
            name = str(chunk.entity_path).lstrip("/")
            for f, v in zip(
                batch.column("frame").to_pylist(),
                batch.column("Scalars:scalars").to_pylist(),
                strict=True,
            ):
                entities.setdefault(name, {})[f] = v[0]
    golden = read_run(GOLDEN)
    vx = golden.series["command/vx_mps"]
    dev = entities["deviation/command/vx_mps"]
    assert sorted(dev) == sorted(vx)
    assert all(dev[f] == pytest.approx(abs(vx[f])) for f in vx)
    assert all(v == 0 for v in entities["deviation/servo/mean_px"].values())
    assert entities["base/servo/mean_px"] == entities["other/servo/mean_px"]


@pytest.mark.slow
def test_a_suite_of_baselines_fails_on_the_one_with_a_changed_setting(tmp_path: Path) -> None:
    """A folder of two baselines: the golden run, and the golden run whose recorded scenario
    says another gain than the one its commands were computed with. The suite fails on that
    one, names frame 0 and a command axis, and says the other passed; ``--set`` of the same
    change on the golden run is a what-if: reported, not failed."""
    suite = tmp_path / "baselines"
    suite.mkdir()
    (suite / "golden.rrd").write_bytes(GOLDEN.read_bytes())
    changed = read_run(GOLDEN).scenario_toml or ""
    assert 'gain_mode = "adaptive"' in changed and "\ngain = 1.0\n" in changed
    changed = changed.replace('gain_mode = "adaptive"', 'gain_mode = "constant"')
    changed = changed.replace("\ngain = 1.0\n", "\ngain = 0.3\n")
    _rewrite(suite / "changed.rrd", scenario=changed)
    out = tmp_path / "suite.json"
    r = vservo("replay", str(suite), "--check", "--json", str(out), "--jobs", "2", *_endpoint())
    print(r.stdout)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "check: FAILED (1 of 2 passed)" in r.stdout
    result = json.loads(out.read_text())
    assert result["passed"] == 1 and result["failed"] == 1 and not result["all_passed"]
    by_name = {Path(x["recording"]).name: x for x in result["recordings"]}
    assert by_name["golden.rrd"]["result"] == "pass" and by_name["golden.rrd"]["recomputed"] == 15
    bad = by_name["changed.rrd"]
    assert bad["result"] == "fail" and bad["first_deviation"]["frame"] == 0
    assert bad["first_deviation"]["signal"].startswith("command/")
    assert bad["signals"]["servo/mean_px"]["ok"]  # the features did not change: the law did
    assert not bad["signals"]["command/vx_mps"]["ok"]
    assert "0 command/" in r.stdout  # the table's first deviation
    loose = vservo(
        "replay", str(suite / "changed.rrd"), "--check", "--tolerance", "command=10", *_endpoint()
    )
    assert loose.returncode == 0, loose.stdout + loose.stderr
    what_if = tmp_path / "what-if.json"
    w = vservo(
        "replay",
        str(GOLDEN),
        "--check",
        "--set",
        'control.gain_mode="constant"',
        "--set",
        "control.gain=0.3",
        "--json",
        str(what_if),
        *_endpoint(),
    )
    assert w.returncode == 0, w.stdout + w.stderr
    assert "what-if: leaves the recording at frame 0" in w.stdout and "open-loop" in w.stdout
    assert json.loads(what_if.read_text())["recordings"][0]["result"] == "what-if"


@pytest.mark.slow
def test_a_real_time_run_with_images_encoded_on_the_bus_replays_exactly(tmp_path: Path) -> None:
    """Real time, the camera's images travel as JPEG and the recorder keeps those bytes: the
    lockstep replay of the frames the pipeline processed gives the recorded commands and
    errors exactly. The same run with raw images, recorded as JPEG, is refused."""
    rec = tmp_path / "rt.rrd"
    r = vservo(
        "run",
        "--scenario",
        str(GOLDEN_SCENARIO),
        "--realtime",
        "--max-iterations",
        "20",
        "--set",
        'camera.encoding="jpeg"',
        "--set",
        'recording.images="jpeg"',
        "--record",
        str(rec),
        *_endpoint(),
    )
    assert rec.exists(), r.stdout + r.stderr
    run = read_run(rec)
    assert run.mode == "realtime" and run.meta["bus_encoding"] == "jpeg"
    assert len(run.commanded) >= 15 and run.inexact_images() is None
    out = tmp_path / "rt.json"
    c = vservo("replay", str(rec), "--check", "--json", str(out), *_endpoint())
    assert c.returncode == 0, c.stdout + c.stderr
    result = json.loads(out.read_text())["recordings"][0]
    assert result["replayed"] == "lockstep" and result["recomputed"] == len(run.commanded)
    assert all(s["max_abs_deviation"] == 0.0 for s in result["signals"].values()), result
    lossy = tmp_path / "lossy.rrd"
    vservo(
        "run",
        "--scenario",
        str(GOLDEN_SCENARIO),
        "--realtime",
        "--max-iterations",
        "5",
        "--set",
        'recording.images="jpeg"',
        "--record",
        str(lossy),
        *_endpoint(),
    )
    refused = vservo("replay", str(lossy), "--check", *_endpoint())
    assert refused.returncode == 2 and "camera.encoding" in refused.stderr, refused.stderr


def test_the_pytest_plugin_costs_nothing_until_baselines_are_asked_for() -> None:
    """pytest loads the plugin in every run where vservo is installed: importing it must not
    import the replay (Zenoh, rerun, OpenCV, NumPy), about a second each time."""
    code = (
        "import sys, vservo.deploy.pytest_plugin; "
        "print(sorted(m for m in sys.modules if m.startswith('vservo') "
        "or m in ('zenoh', 'rerun', 'cv2', 'numpy')))"
    )
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert r.stdout.split() == ["['vservo',", "'vservo.deploy',", "'vservo.deploy.pytest_plugin']"]


@pytest.mark.slow
def test_the_pytest_plugin_makes_each_baseline_a_test(tmp_path: Path) -> None:
    """pytest itself, in a subprocess, with ``--vservo-baselines``: one item per recording,
    named by it; the failing one's message names the frame and the signal."""
    suite = tmp_path / "baselines"
    suite.mkdir()
    (suite / "golden.rrd").write_bytes(GOLDEN.read_bytes())
    _rewrite(suite / "doubled.rrd", command_scale=2.0)
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "pytest",
            "--vservo-baselines",
            str(suite),
            "-p",
            "no:cacheprovider",
            "-rf",
            "-v",
        ],
        cwd=tmp_path,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    print(r.stdout)
    assert r.returncode == 1, r.stdout + r.stderr
    assert "collected 2 items" in r.stdout and "1 failed, 1 passed" in r.stdout
    assert "baselines/doubled.rrd::replay" in r.stdout and "golden.rrd::replay" in r.stdout
    assert "frame 0: command/vx_mps out of tolerance" in r.stdout


@pytest.mark.slow
def test_lockstep_runs_are_bit_for_bit_repeatable(tmp_path: Path) -> None:
    runs = []
    for k in range(2):
        rec = tmp_path / f"run{k}.rrd"
        r = vservo(
            "run",
            "--scenario",
            str(GOLDEN_SCENARIO),
            "--max-iterations",
            "6",
            "--record",
            str(rec),
            *_endpoint(),
        )
        assert rec.exists(), r.stdout + r.stderr
        runs.append(read_run(rec))
    a, b = runs
    common = sorted(set(a.frames) & set(b.frames))
    assert len(common) >= 6
    for f in common:
        assert np.array_equal(a.images[f], b.images[f]), f
    for name in a.series:
        if name.startswith("timing/"):
            continue  # wall-clock times differ by nature
        fa, va = a.signal(name)
        fb, vb = b.signal(name)
        # Frames both runs recorded for this signal: a frame already on its way when the run
        # stopped at its limit may or may not reach the recorder before it stops.
        both = np.intersect1d(fa, fb)
        assert set(range(6)) <= set(both.tolist()), (name, fa, fb)
        keep_a, keep_b = np.isin(fa, both), np.isin(fb, both)
        np.testing.assert_array_equal(va[keep_a], vb[keep_b], err_msg=name)


@pytest.mark.slow
def test_report_draws_the_paper_figures_and_a_summary(tmp_path: Path) -> None:
    out = tmp_path / "report"
    r = vservo("report", str(GOLDEN), str(GOLDEN), "--out", str(out))
    assert r.returncode == 0, r.stderr
    for name in ("positioning_errors.png", "velocities.png", "feature_error.png", "path.png"):
        png = (out / name).read_bytes()
        assert png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
    summary = (out / "summary.md").read_text()
    assert (
        "golden-paper-exp1" in summary and "| golden |" in summary and "| golden (2) |" in summary
    )
    bad = vservo("report", str(tmp_path / "nope.rrd"))
    assert bad.returncode == 2 and "no such file" in bad.stderr


@pytest.mark.slow
def test_a_killed_recorder_loses_at_most_its_last_second_and_continues(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    robot = "killrec"
    rec = tmp_path / "k.rrd"
    part = tmp_path / "k.part1.rrd"
    scenario = tmp_path / "long.toml"
    scenario.write_text(
        GOLDEN_SCENARIO.read_text().replace("max_iterations = 15", "max_iterations = 1000")
    )
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vservo.deploy.cli",
            "up",
            "--scenario",
            str(scenario),
            "--endpoint",
            endpoint,
            "--robot",
            robot,
            "--record",
            str(rec),
        ],
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        stdin=subprocess.DEVNULL,
    )

    def status() -> dict | None:
        s = vservo("status", "--json", "--endpoint", endpoint, "--robot", robot, timeout=30)
        return json.loads(s.stdout) if s.returncode == 0 else None

    try:
        rows = wait_for(
            lambda: (s := status()) and {r["name"]: r for r in s["services"]}, 90.0, interval=0.5
        )
        assert rows, "the stack did not come up"
        assert wait_for(
            lambda: (
                (s := status())
                and any(r["name"] == "recorder" and (r["seq"] or 0) >= 10 for r in s["services"])
            ),
            90.0,
        )
        recorder = next(r for r in status()["services"] if r["name"] == "recorder")  # type: ignore[index]
        seen = recorder["seq"]
        # Killed once frame `seen` is on disk (flushed), not after a guessed pause.
        assert wait_for(lambda: seen in read_run(rec).frames, 60.0), "never flushed"
        os.kill(recorder["pid"], signal.SIGKILL)
        assert wait_for(
            lambda: (
                (s := status())
                and any(
                    r["name"] == "recorder" and r["restarts"] == 1 and r["state"] == "ready"
                    for r in s["services"]
                )
            ),
            60.0,
        )
        # The new segment carries on: frames after the kill reach the disk.
        assert wait_for(lambda: part.exists() and max(read_run(rec).frames) > seen + 1, 60.0)
    finally:
        up.send_signal(signal.SIGINT)
        up.wait(timeout=60)
    assert rec.exists() and part.exists()
    run = read_run(rec)
    assert run.paths == [rec, part]
    assert set(range(seen + 1)) <= set(run.frames)  # everything up to the kill, flushed
    assert max(run.frames) > seen + 1  # and the new segment carries on


def _image_columns(path: Path) -> set[str]:
    """The component columns under ``camera/image`` in a recording (rerun's own reader)."""
    from rerun.chunk import RrdReader

    names: set[str] = set()
    for chunk in RrdReader(path).stream().to_chunks():
        if str(chunk.entity_path).lstrip("/") == "camera/image" and not chunk.is_static:
            names |= set(chunk.to_record_batch().schema.names)
    return names


@pytest.mark.slow
def test_real_time_records_jpeg_under_a_megabyte_a_second_lockstep_stays_lossless(
    tmp_path: Path,
) -> None:
    rt, lock = tmp_path / "rt.rrd", tmp_path / "lock.rrd"
    r = vservo(
        "run", "--realtime", "--record", str(rt), "--json", str(tmp_path / "rt.json"), *_endpoint()
    )
    assert r.returncode == 0, r.stdout + r.stderr
    run = read_run(rt)
    sc = scenario_from_toml(run.scenario_toml or "")
    assert (sc.camera.width, sc.camera.height, sc.run.rate_hz) == (640, 480, 10.0)
    assert "EncodedImage:blob" in _image_columns(rt) and len(run.images) >= 10
    seconds = (max(run.frames) + 1) / sc.run.rate_hz  # of run: frames at the tick rate
    size = sum(p.stat().st_size for p in run.paths)
    assert size / seconds <= 1e6, f"{size / seconds / 1e6:.2f} MB per second of run"
    r = vservo("run", "--max-iterations", "3", "--record", str(lock), *_endpoint())
    assert r.returncode in (0, 1), r.stdout + r.stderr
    assert "Image:buffer" in _image_columns(lock)  # raw: what the pipeline saw, exactly


@pytest.mark.slow
def test_low_disk_stops_the_images_keeps_the_rest_and_says_so(tmp_path: Path) -> None:
    """``recording.min_free_mb`` above any disk's free space: the guard's low-disk path on
    the real free space of the recording's disk."""
    rec = tmp_path / "low.rrd"
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    robot = f"low{os.getpid()}"
    up = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vservo.deploy.cli",
            "up",
            "--endpoint",
            endpoint,
            "--robot",
            robot,
            "--record",
            str(rec),
            "--set",
            "recording.min_free_mb=1e9",
        ],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        stdin=subprocess.DEVNULL,
    )
    lines: list[str] = []
    reader = threading.Thread(target=lines.extend, args=(up.stdout or [],), daemon=True)
    reader.start()

    def recorder() -> dict | None:
        s = vservo("status", "--json", "--endpoint", endpoint, "--robot", robot, timeout=30)
        rows = json.loads(s.stdout)["services"] if s.returncode == 0 else []
        row = next((r for r in rows if r["name"] == "recorder"), None)
        ok = row and row["notes"].get("disk") and row["counters"].get("images_skipped", 0) >= 5
        return row if ok else None

    try:
        row = wait_for(recorder, 120.0, interval=0.5)
        assert row, "".join(lines)
        human = vservo("status", "--endpoint", endpoint, "--robot", robot)
        assert "recorder: disk low:" in human.stdout, human.stdout
    finally:
        up.send_signal(signal.SIGINT)
        assert up.wait(timeout=60) == 130
        reader.join(timeout=10)
    assert any("disk low:" in x and "camera images not recorded" in x for x in lines), lines
    run = read_run(rec)
    assert run.images == {} and len(run.series["servo/mean_px"]) >= 5  # scalars all there
