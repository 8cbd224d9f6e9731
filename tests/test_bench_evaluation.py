"""The benchmark's measures on cases whose answer is known."""

from __future__ import annotations

import numpy as np

from vservo.deploy.bench.evaluation import score_pair, synthetic_warps
from vservo.shared.vision.features import Detector


def test_identity_pair_scores_one_and_a_wrong_homography_scores_nothing(photos: dict) -> None:
    img = photos["camera"]
    f = Detector("sift", 500).detect_and_describe(img)
    same = score_pair(f.xy, f.descriptors, f.xy, f.descriptors, np.eye(3), img.shape, img.shape)
    assert same.n_common == len(f) and same.repeatability == 1.0
    assert same.matching_score > 0.9 and same.precision == 1.0 and same.homography_ok
    shifted = np.array([[1.0, 0, 40], [0, 1, 0], [0, 0, 1]])  # the truth claimed 40 px off
    wrong = score_pair(f.xy, f.descriptors, f.xy, f.descriptors, shifted, img.shape, img.shape)
    assert wrong.repeatability < 0.1 and wrong.correct < 10 and not wrong.homography_ok


def test_synthetic_warps_are_seeded_and_cover_every_family(photos: dict) -> None:
    img = photos["camera"][:240, :320]
    a, b = synthetic_warps(img, seed=3), synthetic_warps(img, seed=3)
    assert {w.family for w in a} == {
        "rotation",
        "scale",
        "perspective",
        "illumination",
        "blur",
        "noise",
        "jpeg",
        "defocus",
        "motion",
    }
    for wa, wb in zip(a, b, strict=True):
        assert np.array_equal(wa.image, wb.image) and np.array_equal(wa.H, wb.H)
        assert wa.image.shape == img.shape and wa.image.dtype == np.uint8


def test_blur_kernels_are_the_shapes_they_model() -> None:
    from vservo.deploy.bench.evaluation import defocus_kernel, jpeg, motion_kernel

    disc = defocus_kernel(3.0)
    assert disc.shape == (7, 7) and np.isclose(disc.sum(), 1.0)
    assert disc[3, 3] == disc.max() and disc[0, 0] == 0.0  # flat inside, nothing at the corner
    assert np.allclose(disc, disc.T) and np.allclose(disc, disc[::-1])
    line = motion_kernel(9.0, 0.0)
    assert np.isclose(line.sum(), 1.0) and np.count_nonzero(line.sum(axis=1)) <= 2  # a row
    tilted = motion_kernel(9.0, 90.0)
    assert np.count_nonzero(tilted.sum(axis=0)) <= 2  # a column
    img = (np.random.default_rng(0).random((64, 64)) * 255).astype(np.uint8)
    assert (
        np.abs(jpeg(img, 30).astype(int) - img).mean()
        > np.abs(jpeg(img, 90).astype(int) - img).mean()
    )
