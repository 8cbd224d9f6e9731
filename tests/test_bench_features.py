"""``vservo bench features`` end to end, as a user runs it, on a photo and on a folder laid
out like the Oxford sequences."""

from __future__ import annotations

import json
from functools import partial
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import vservo

_vservo = partial(vservo, timeout=600)


def _oxford_folder(root: Path, image: np.ndarray) -> None:
    seq = root / "camera-seq"
    seq.mkdir(parents=True)
    cv2.imwrite(str(seq / "img1.png"), image)
    h, w = image.shape
    for k, (deg, s) in enumerate([(8.0, 0.9), (20.0, 1.2)], start=2):
        H = np.vstack([cv2.getRotationMatrix2D((w / 2, h / 2), deg, s), [0, 0, 1]])
        cv2.imwrite(str(seq / f"img{k}.png"), cv2.warpPerspective(image, H, (w, h)))
        np.savetxt(seq / f"H1to{k}p", H)


@pytest.mark.slow
def test_bench_features_prints_a_table_and_writes_json(tmp_path: Path, photos: dict) -> None:
    _oxford_folder(tmp_path / "data", photos["camera"])
    out = tmp_path / "features.json"
    r = _vservo(
        "bench",
        "features",
        "--photos",
        "camera",
        "--detectors",
        "surf",
        "orb",
        "--repeats",
        "1",
        "--data",
        str(tmp_path / "data"),
        "--json",
        str(out),
    )
    assert r.returncode == 0, r.stderr
    assert "matching score by family" in r.stdout and "surf" in r.stdout
    result = json.loads(out.read_text())
    assert set(result["sets"]) == {"photos", "data"}
    photo = result["sets"]["photos"]
    assert set(photo) == {"surf", "orb"} and photo["surf"]["pairs"]
    assert len(photo["surf"]["pairs"]) == 30 and photo["surf"]["ms_per_image"] > 0
    families = photo["surf"]["families"]
    assert {"jpeg", "defocus", "motion", "blur"} <= set(families)
    assert sum(f["pairs"] for f in families.values()) == 30
    assert "repeatability by family" in r.stdout and "jpeg" in r.stdout
    # Both pairs' homographies recovered, and matches well above chance: rotations of 8° and
    # 20° with scales 0.9 and 1.2 of a 512×512 photo leave SURF a matching score of about
    # 0.29 (0.35 at the paper's first-octave step 2, whose 1000 points include more large
    # scales).
    data = result["sets"]["data"]["surf"]
    assert data["homography_ok"] == 2 and data["matching_score"] > 0.2


@pytest.mark.slow
def test_bench_features_rejects_bad_arguments(tmp_path: Path) -> None:
    r = _vservo("bench", "features", "--data", str(tmp_path / "missing"))
    assert r.returncode != 0 and "not a directory" in r.stderr
    r = _vservo("bench", "features", "--detectors", "surf", "brisk")
    assert r.returncode != 0 and "unknown detector" in r.stderr


@pytest.mark.slow
def test_bench_robust_compares_every_method_on_the_same_scenes(tmp_path: Path) -> None:
    out = tmp_path / "robust.json"
    r = _vservo(
        "bench",
        "robust",
        "--trials",
        "4",
        "--sizes",
        "60",
        "--methods",
        "prosac",
        "ransac",
        "opencv-prosac",
        "--json",
        str(out),
    )
    assert r.returncode == 0, r.stderr
    assert "success %" in r.stdout
    rows = json.loads(out.read_text())["rows"]
    assert len(rows) == 3 * 4 * 3  # orders × inlier ratios × methods
    sorted_easy = [x for x in rows if x["order"] == "sorted" and x["inlier_ratio"] == 0.9]
    assert all(x["success"] == 1.0 for x in sorted_easy)
    assert all(x["hypotheses_median"] is None for x in rows if x["method"] == "opencv-prosac")
    hard = json.loads(out.read_text())["hard"]
    assert {(x["case"], x["method"]) for x in hard} == {
        (case, m)
        for case in ("low inlier ratio", "wide baseline", "near-degenerate", "two planes")
        for m in ("prosac", "ransac", "opencv-prosac")
    }
    assert all(0.0 <= x["success"] <= x["success_5px"] <= 1.0 for x in hard)
    assert "hard family" in r.stdout


@pytest.mark.slow
def test_bench_matching_reproduces_figure_6_layout(tmp_path: Path) -> None:
    out = tmp_path / "matching.json"
    r = _vservo("bench", "matching", "--photos", "camera", "--json", str(out))
    assert r.returncode == 0, r.stderr
    rows = json.loads(out.read_text())["sets"]["photos"]
    combos = {(x["detector"], x["estimator"]) for x in rows}
    assert combos == {
        ("sift", "ransac"),
        ("sift", "prosac"),
        ("surf", "ransac"),
        ("surf", "prosac"),
    }
    assert {x["change"] for x in rows} == {"viewpoint", "scale", "illumination", "rotation"}
    assert all(0.0 <= x["efficiency"] <= 1.0 for x in rows)
    surf_light = next(
        x
        for x in rows
        if x["detector"] == "surf" and x["estimator"] == "prosac" and x["change"] == "illumination"
    )
    assert surf_light["homography_success"] == 1.0 and surf_light["paper_percent"] == 97
