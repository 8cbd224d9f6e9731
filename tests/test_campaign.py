"""``vservo bench servo`` and ``vservo bench campaign`` end to end on small sizes, and the
campaign's trial generator."""

from __future__ import annotations

import hashlib
import json
import math
import os
import re
import tomllib
from functools import partial
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import free_port, vservo
from vservo.deploy.bench.campaign.sampling import by_configuration, trial_scenario
from vservo.deploy.bench.campaign.spec import builtin
from vservo.deploy.catalogue import load_scenario
from vservo.deploy.cli import build_parser
from vservo.deploy.output import write_atomic
from vservo.shared.config import scenario_from_toml
from vservo.shared.geometry.frames import homogeneous, rotation_thetau, thetau_rotation

REPO = Path(__file__).resolve().parents[1]


_vservo = partial(vservo, timeout=600.0)
PLANAR, ARM = builtin()


def test_arm_trials_start_within_15_cm_and_20_degrees_of_the_goal() -> None:
    textures = ["astronaut.png"]
    angles = []
    for k in range(60):
        arm = scenario_from_toml(trial_scenario(ARM, 1, k, textures, 300))
        planar = scenario_from_toml(trial_scenario(PLANAR, 1, k, textures, 300))
        assert arm.robot.model == "arm" and arm.perturbations == planar.perturbations
        assert arm.target.texture == planar.target.texture
        d = arm.target.distance_m
        cTo = homogeneous(thetau_rotation(np.radians(arm.start.cMo[3:])), arm.start.cMo[:3])
        cdTc = homogeneous(np.eye(3), [0.0, 0.0, d]) @ np.linalg.inv(cTo)  # cdMo·(cMo)⁻¹
        assert np.all(np.abs(cdTc[:3, 3]) <= 0.15 + 1e-12)
        angles.append(math.degrees(float(np.linalg.norm(rotation_thetau(cdTc[:3, :3])))))
    assert max(angles) <= 20 + 1e-9 and min(angles) < 5 and max(angles) > 15
    assert trial_scenario(ARM, 1, 3, textures, 300) != trial_scenario(ARM, 1, 4, textures, 300)


def test_trials_are_seeded_and_inside_the_papers_ranges() -> None:
    textures = ["astronaut.png"]
    assert trial_scenario(PLANAR, 7, 3, textures, 300) == trial_scenario(
        PLANAR, 7, 3, textures, 300
    )
    assert trial_scenario(PLANAR, 7, 3, textures, 300) != trial_scenario(
        PLANAR, 7, 4, textures, 300
    )
    occluded = 0
    for k in range(60):
        sc = scenario_from_toml(trial_scenario(PLANAR, 1, k, textures, 300))
        assert abs(sc.start.x_m) <= 0.25 and -0.5 <= sc.start.z_m <= 0.2
        assert abs(sc.start.theta_rad) <= 0.3
        assert 0.5 <= sc.perturbations.illumination <= 1.5
        for u0, v0, u1, v1 in sc.perturbations.occlusions:
            occluded += 1
            assert (u1 - u0) * (v1 - v0) <= 0.3 * 0.75 * 0.75 + 1e-9
        assert sc.recording.images == "jpeg"
    assert 15 < occluded < 45  # about half the trials


@pytest.mark.slow
def test_campaign_runs_trials_per_configuration_and_reports(tmp_path: Path) -> None:
    out = tmp_path / "campaign.json"
    r = _vservo(
        "bench",
        "campaign",
        "--trials",
        "2",
        "--seed",
        "5",
        "--workers",
        "2",
        "--configs",
        "default,unicycle,arm",
        "--max-iterations",
        "150",
        "--out",
        str(tmp_path / "c"),
        "--keep",
        "all",
        "--json",
        str(out),
    )
    print(r.stdout)  # the table, kept in the test's log
    assert r.returncode == 0, r.stdout + r.stderr
    result = json.loads(out.read_text())
    assert result["trials"] == 2 and result["seed"] == 5
    assert set(result["configurations"]) == {"default", "unicycle", "arm"}
    for c in result["configurations"].values():  # every trial's stack ran to its end
        assert all(row["cause"] != "stack" for row in c["trials"]), c["trials"]
    arm = result["configurations"]["arm"]
    assert {"translation_mm", "rotation_deg"} == set(arm["final_pose_error"])
    assert 0 < arm["joint_limit_margin_rad"] < 3 and "inside its limits" in r.stdout
    assert result["configurations"]["default"]["joint_limit_margin_rad"] is None
    assert "|Δt| mm" in r.stdout and "|θu| °" in r.stdout
    assert tomllib.loads((tmp_path / "c" / "trial-1-arm.toml").read_text())["robot"]["model"] == (
        "arm"
    )
    default = result["configurations"]["default"]
    for c in result["configurations"].values():  # the path's measures, from the poses
        for row in c["trials"]:
            if row["cause"] != "stack":
                assert row["path_length_m"] > 0 and 0 < row["min_target_in_view"] <= 1
        assert None not in c["final_pose_error"].values() and c["path_ratio"] > 0
    assert len(default["trials"]) == 2 and 0.0 <= result["success_rate"] <= 1.0
    assert result["success_rate"] == default["success_rate"]
    for row in default["trials"]:
        assert row["converged"] or row["cause"] in ("lost", "not-converged", "stack")
    toml = tomllib.loads((tmp_path / "c" / "trial-0.toml").read_text())
    assert toml["name"] == "campaign-5-0"
    # Each run's result beside its recording, as the table has it (file names relative).
    for c in result["configurations"].values():
        for row in c["trials"]:
            stored = json.loads(
                (tmp_path / "c" / f"trial-{row['trial']}-{row['config']}.json").read_text()
            )
            assert stored == {
                **row,
                "recording": Path(row["recording"]).name,
                "log": Path(row["log"]).name,
            }
    assert result["runs_per_hour"] > 0 and "runs per hour" in r.stdout
    # Each worker thread's stack served several runs; a run served after others gives what
    # a fresh stack's `vservo run` of its scenario gives.
    rows = [row for c in result["configurations"].values() for row in c["trials"]]
    assert sorted(row["episode"] for row in rows)[-1] >= 3, rows
    for arm in ("", "-arm"):  # a planar run and an arm's, each on a stack used before
        row = max(
            (r for r in rows if (r["config"] == "arm") == bool(arm)), key=lambda r: r["episode"]
        )
        assert row["episode"] >= 2, rows
        config = row["config"]
        scenario = tmp_path / "c" / f"trial-{row['trial']}{arm}.toml"
        overrides = by_configuration(builtin())[config].configurations[config]
        sets = [a for item in overrides for a in ("--set", item)]
        fresh = _vservo(
            "run",
            "--scenario",
            str(scenario),
            *sets,
            "--json",
            str(tmp_path / f"fresh-{config}.json"),
            "--record",
            str(tmp_path / f"fresh-{config}.rrd"),
            "--endpoint",
            f"tcp/127.0.0.1:{free_port()}",
        )
        assert fresh.returncode in (0, 1), fresh.stdout + fresh.stderr
        summary = json.loads((tmp_path / f"fresh-{config}.json").read_text())
        for field in (
            "converged",
            "iterations",
            "final_feature_error_px",
            "final_pose_error",
            "lost_frames",
            "path_length_m",
            "straight_line_m",
            "min_target_in_view",
            "inlier_ratio",
            "inlier_ratio_min",
            "joint_limit_margin_rad",
        ):
            assert row[field] == summary[field], (config, field)
    # The campaign's recordings overlay in one report, a row and a curve per run.
    recordings = sorted(str(p) for p in (tmp_path / "c").glob("trial-*.rrd"))
    assert len(recordings) == 6
    for rec in recordings:  # each trial's services' log, beside its recording
        log = Path(rec).with_suffix(".log").read_text()
        assert "[features] INFO vservo.features: ready" in log, log
    rep = _vservo("report", *recordings, "--out", str(tmp_path / "report"))
    assert rep.returncode == 0, rep.stdout + rep.stderr
    summary = (tmp_path / "report" / "summary.md").read_text()
    for rec in recordings:
        assert Path(rec).stem in summary
    assert (tmp_path / "report" / "positioning_errors.png").stat().st_size > 10_000
    # The same folder again: refused before anything runs, saying the way out.
    before = sorted(p.name for p in (tmp_path / "c").iterdir())
    again = _vservo(
        "bench", "campaign", "--trials", "2", "--seed", "5", "--out", str(tmp_path / "c")
    )
    assert again.returncode == 2, again.stdout + again.stderr
    assert "already holds a campaign's results" in again.stderr and "--resume" in again.stderr
    assert sorted(p.name for p in (tmp_path / "c").iterdir()) == before


def test_a_result_is_written_whole_or_not_at_all(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    path = tmp_path / "trial-0-default.json"
    write_atomic(path, b'{"old": 1}')
    assert path.read_bytes() == b'{"old": 1}' and oct(path.stat().st_mode & 0o777) == "0o644"

    def killed(*_: object) -> None:  # the process dies between writing and renaming
        raise KeyboardInterrupt

    monkeypatch.setattr(os, "replace", killed)
    with pytest.raises(KeyboardInterrupt):
        write_atomic(path, b'{"new": 2}')
    assert path.read_bytes() == b'{"old": 1}'  # the old result, whole
    assert sorted(p.name for p in tmp_path.iterdir()) == [path.name]  # no temporary left


def test_the_campaign_defaults_fit_the_common_question() -> None:
    args = build_parser().parse_args(["bench", "campaign"])
    assert args.configs is None and args.workers == (os.cpu_count() or 1)  # None: "default"


@pytest.mark.slow
def test_bench_servo_prints_the_table_with_the_papers_numbers(tmp_path: Path) -> None:
    out = tmp_path / "servo.json"
    r = _vservo(
        "bench",
        "servo",
        "--scenarios",
        "paper-exp1",
        "--detectors",
        "surf",
        "--estimators",
        "prosac",
        "ransac",
        "--json",
        str(out),
    )
    assert r.returncode == 0, r.stdout + r.stderr
    rows = json.loads(out.read_text())["rows"]
    assert [(x["detector"], x["estimator"]) for x in rows] == [
        ("surf", "prosac"),
        ("surf", "ransac"),
    ]
    keys = {
        "scenario",
        "detector",
        "estimator",
        "converged",
        "iterations",
        "final_feature_error_px",
        "final_pose_error",
        "mismatches",
        "ms_per_iteration",
    }
    for x in rows:
        assert keys <= set(x) and x["converged"] and x["mismatches"] == 0
    assert "λ = 1" in r.stdout and "70" in r.stdout  # the paper's count beside ours
    bad = _vservo("bench", "servo", "--scenarios", "no-such-scenario")
    assert bad.returncode == 2 and "no such scenario" in bad.stderr


def test_the_packaged_campaigns_draw_the_trials_of_vservo_0_1() -> None:
    """The built-in configurations became campaign files: their trial scenarios are those of
    the release before (digests in tests/data, taken from it; the two camera fields added
    since, at their defaults, left out), so that a seeded campaign's rows are too."""
    ref = json.loads((REPO / "tests" / "data" / "campaign-trials-0.1.0.json").read_text())
    for name, digest in ref["sha256"].items():
        kind, k = name.split("-")
        text = trial_scenario(
            ARM if kind == "arm" else PLANAR, ref["seed"], int(k), ref["textures"], 300
        )
        old = "".join(
            line
            for line in text.splitlines(keepends=True)
            if line not in ('encoding = "raw"\n', "jpeg_quality = 90\n")
        )
        assert hashlib.sha256(old.encode()).hexdigest() == digest, name
    names = list(by_configuration(builtin()))
    assert names[:2] == ["default", "paper"] and names[-1] == "arm" and len(names) == 16


USER_CAMPAIGN = """
name = "my-robot"
seed = 4

[robot]
model = "unicycle"
camera_offset_m = 0.1

[camera]
width = 320
height = 240
fx = 300.0
fy = 300.0
cx = 159.5
cy = 119.5

[target]
texture = "poster.png"

[run]
max_iterations = 60

[campaign]
textures = ["scenario"]

[campaign.start]
x_m = [-0.05, 0.05]
z_m = [-0.1, 0.0]
theta_rad = [-0.05, 0.05]

[campaign.perturbations]
illumination = [0.9, 1.1]
noise_sigma = [0.0, 1.0]
blur_sigma_px = [0.0, 0.5]
occlusion_probability = 0.0

[campaign.configurations]
mine = []
slow = ["control.gain=0.3", 'control.gain_mode="constant"']
"""


def _user_campaign(folder: Path) -> Path:
    import cv2
    import skimage.data

    img = skimage.data.coffee()
    cv2.imwrite(str(folder / "poster.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    path = folder / "my-robot.toml"
    path.write_text(USER_CAMPAIGN)
    return path


def test_a_campaign_file_of_ones_own_scenario_is_validated_and_drawn_from(tmp_path: Path) -> None:
    from vservo.deploy.bench.campaign.sampling import textures
    from vservo.deploy.bench.campaign.spec import load_campaign
    from vservo.shared.config import ConfigError

    path = _user_campaign(tmp_path)
    campaign = load_campaign(path)
    assert campaign.key == "my-robot" and not campaign.arm
    # the same file is the user's scenario: `vservo run --scenario` leaves [campaign] out
    assert load_scenario(path) == campaign.scenario
    assert list(campaign.configurations) == ["mine", "slow"]
    out = tmp_path / "out"
    out.mkdir()
    tex = textures(campaign, out)
    assert (
        tex == ["poster.png"]
        and (out / "poster.png").read_bytes() == (tmp_path / "poster.png").read_bytes()
    )
    for k in range(20):
        sc = scenario_from_toml(trial_scenario(campaign, 2, k, tex, 60))
        assert sc.robot.model == "unicycle" and sc.camera.width == 320
        assert abs(sc.start.x_m) <= 0.05 and -0.1 <= sc.start.z_m <= 0.0
        assert 0.9 <= sc.perturbations.illumination <= 1.1 and not sc.perturbations.occlusions
        assert sc.target.texture == "poster.png"
    bad = {
        "x_m = [-0.05, 0.05]": ("x_m = [0.05, -0.05]", "campaign.start.x_m"),
        "z_m = [-0.1, 0.0]": ("translation_m = [0.1, 0.1, 0.1]", "not a start range"),
        'slow = ["control.gain=0.3"': ('slow = ["control.gian=0.3"', "configurations.slow"),
        "[campaign": ("[campagne", "no [campaign] section"),
        'textures = ["scenario"]': ('textures = ["nope.png"]', "no file"),
    }
    for old, (new, said) in bad.items():
        path.write_text(USER_CAMPAIGN.replace(old, new))
        with pytest.raises(ConfigError, match=re.escape(said)):
            load_campaign(path)


@pytest.mark.slow
def test_a_campaign_of_a_user_scenario_runs_its_configurations(tmp_path: Path) -> None:
    path = _user_campaign(tmp_path)
    out = tmp_path / "campaign.json"
    r = _vservo(
        "bench",
        "campaign",
        "--scenario",
        str(path),
        "--trials",
        "2",
        "--seed",
        "2",
        "--workers",
        "2",
        "--out",
        str(tmp_path / "c"),
        "--json",
        str(out),
    )
    assert r.returncode == 0, r.stdout + r.stderr
    result = json.loads(out.read_text())
    assert list(result["configurations"]) == ["mine", "slow"]
    for c in result["configurations"].values():
        assert len(c["trials"]) == 2 and all(row["cause"] != "stack" for row in c["trials"])
    assert (tmp_path / "c" / "trial-1-my-robot.toml").exists()
    assert (tmp_path / "c" / "poster.png").exists()
