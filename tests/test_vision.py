"""Detectors, matching and robust homographies on real photographs under known homographies."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vservo.shared.config import FeaturesConfig
from vservo.shared.vision.features import Detector, to_gray
from vservo.shared.vision.matching import match
from vservo.shared.vision.pipeline import FeaturePipeline
from vservo.shared.vision.robust import METHODS, estimate_homography


def _known_homography(shape: tuple[int, int], angle_deg: float, scale: float) -> np.ndarray:
    h, w = shape
    A = cv2.getRotationMatrix2D((w / 2, h / 2), angle_deg, scale)
    H = np.vstack([A, [0, 0, 1]])
    H[2, :2] = [2e-5, -1e-5]  # a little perspective
    return H


def _corner_error(H_est: np.ndarray, H_true: np.ndarray, shape: tuple[int, int]) -> float:
    h, w = shape
    corners = np.array([[0, 0], [w - 1, 0], [w - 1, h - 1], [0, h - 1]], np.float64)
    a = cv2.perspectiveTransform(corners[None], H_est)[0]
    b = cv2.perspectiveTransform(corners[None], H_true)[0]
    return float(np.linalg.norm(a - b, axis=1).max())


@pytest.mark.parametrize("name", ["surf", "sift", "orb"])
def test_detector_is_deterministic_and_sorted(photos: dict, name: str) -> None:
    det = Detector(name, 800)
    a = det.detect_and_describe(photos["astronaut"])
    b = det.detect_and_describe(photos["astronaut"])
    assert 300 < len(a) <= 800
    assert np.array_equal(a.xy, b.xy) and np.array_equal(a.descriptors, b.descriptors)
    assert np.all(np.diff(a.response) <= 0)
    assert a.binary == (name == "orb")
    assert (a.laplacian is not None) == (name == "surf")


def test_bad_images_raise_clear_errors() -> None:
    with pytest.raises(ValueError, match="uint8"):
        to_gray(np.zeros((64, 64), np.float64))
    with pytest.raises(ValueError, match=r"\(H, W\) or \(H, W, 3\)"):
        to_gray(np.zeros((64, 64, 4), np.uint8))
    with pytest.raises(ValueError, match="too small"):
        to_gray(np.zeros((8, 64), np.uint8))
    with pytest.raises(ValueError, match="unknown detector"):
        Detector("surf-ish")


@pytest.mark.parametrize("photo", ["astronaut", "coffee", "camera"])
@pytest.mark.parametrize("method", METHODS)
def test_homography_recovered_on_real_photos(photos: dict, photo: str, method: str) -> None:
    img = photos[photo]
    H_true = _known_homography(img.shape, angle_deg=12.0, scale=0.85)
    warped = cv2.warpPerspective(img, H_true, (img.shape[1], img.shape[0]))
    warped = np.clip(warped.astype(np.float32) * 0.6, 0, 255).astype(np.uint8)  # 40 % darker
    det = Detector("sift", 1500)
    fa, fb = det.detect_and_describe(img), det.detect_and_describe(warped)
    m = match(fa.descriptors, fb.descriptors, ratio=0.8)
    assert len(m) > 100
    assert np.all(np.diff(m.ratio) >= 0), "matches must be sorted best-first"
    result = estimate_homography(fa.xy[m.idx_a], fb.xy[m.idx_b], method=method)
    assert result.H is not None, result.stop_reason
    assert _corner_error(result.H, H_true, img.shape) < 2.0
    # Inliers really are consistent with the true homography.
    src = fa.xy[m.idx_a][result.inliers].astype(np.float64)
    dst = fb.xy[m.idx_b][result.inliers].astype(np.float64)
    err = np.linalg.norm(cv2.perspectiveTransform(src[None], H_true)[0] - dst, axis=1)
    assert np.mean(err < 3.0) > 0.97


def test_injected_outliers_are_rejected() -> None:
    rng = np.random.default_rng(11)
    H = np.array([[0.9, 0.1, 20.0], [-0.05, 1.1, -10.0], [1e-4, 2e-5, 1.0]])
    src = rng.uniform(0, 640, (400, 2))
    dst = cv2.perspectiveTransform(src[None], H)[0] + rng.normal(0, 0.5, (400, 2))
    outlier = rng.random(400) < 0.5
    dst[outlier] = rng.uniform(0, 640, (int(outlier.sum()), 2))
    result = estimate_homography(src, dst, method="opencv-prosac", threshold_px=3.0)
    assert result.H is not None
    precision = np.mean(~outlier[result.inliers])
    recall = np.mean(result.inliers[~outlier])
    assert precision > 0.98 and recall > 0.9


@pytest.mark.parametrize(
    ("src", "reason"),
    [
        (np.zeros((3, 2)), "3 correspondences"),
        (np.array([[0, 0], [1, 1], [2, 2], [3, 3], [4, 4.0]]), "collinear"),
        (np.array([[0, 0], [0, 0], [1, 0], [1, 0], [0, 1.0]]), "fewer than 4 distinct"),
        (np.array([[0, 0], [np.nan, 0], [1, 0], [1, 1], [0, 1.0]]), "non-finite"),
    ],
)
def test_degenerate_input_gives_no_model(src: np.ndarray, reason: str) -> None:
    result = estimate_homography(src, src + 1.0)
    assert result.H is None and reason in result.stop_reason
    assert result.inliers.shape == (len(src),) and not result.inliers.any()


def test_unknown_method_raises() -> None:
    with pytest.raises(ValueError, match="unknown estimator"):
        estimate_homography(np.zeros((4, 2)), np.zeros((4, 2)), method="prosac-9000")


def test_matching_rejects_mismatched_descriptors() -> None:
    with pytest.raises(ValueError, match="alike"):
        match(np.zeros((3, 128), np.float32), np.zeros((3, 64), np.float32))
    assert len(match(np.zeros((0, 128), np.float32), np.zeros((5, 128), np.float32))) == 0


@pytest.mark.parametrize("name", ["surf", "sift"])
def test_nearest_neighbours_are_opencvs_exact_ones(photos: dict, name: str) -> None:
    # Our L2 matcher against OpenCV's brute-force one on real descriptors of a warped photo:
    # the same nearest neighbour for every row, and the same distances to float32 rounding.
    det = Detector(name, 1000)
    img = photos["coffee"]
    warped = cv2.warpPerspective(img, _known_homography(img.shape, 25, 0.8), img.shape[::-1])
    a, b = det.detect_and_describe(img), det.detect_and_describe(warped)
    pairs = cv2.BFMatcher(cv2.NORM_L2).knnMatch(a.descriptors, b.descriptors, k=2)
    cv_idx = np.array([p[0].trainIdx for p in pairs])
    cv_d = np.array([[p[0].distance, p[1].distance] for p in pairs])
    cv_ratio = cv_d[:, 0] / cv_d[:, 1]
    m = match(a.descriptors, b.descriptors, ratio=1.0)
    assert len(m) == len(a) - np.count_nonzero(cv_ratio >= 1.0)
    assert np.array_equal(m.idx_b, cv_idx[m.idx_a])
    np.testing.assert_allclose(m.distance, cv_d[m.idx_a, 0], rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(m.ratio, cv_ratio[m.idx_a], rtol=1e-5, atol=1e-6)
    back = cv2.BFMatcher(cv2.NORM_L2).match(b.descriptors, a.descriptors)
    nearest_a = np.array([k.trainIdx for k in back])
    mutual = match(a.descriptors, b.descriptors, ratio=1.0, mutual=True)
    expected = m.idx_a[nearest_a[m.idx_b] == m.idx_a]
    assert np.array_equal(np.sort(mutual.idx_a), np.sort(expected))


def test_matching_is_exact_and_the_same_on_any_number_of_threads(
    monkeypatch: pytest.MonkeyPatch,
) -> None:
    # Near-ties that float32 dot products cannot tell apart: rows of b one float32 ulp of
    # distance apart, and exact duplicates (the lower index wins, the ratio is 1: refused).
    # Every thread asked for gets a share, however small.
    monkeypatch.setattr("vservo.shared.vision.matching.MIN_SHARE_PRODUCTS", 1)
    rng = np.random.default_rng(7)
    a = rng.standard_normal((300, 64)).astype(np.float32)
    a /= np.linalg.norm(a, axis=1, keepdims=True)
    b = np.concatenate([a[:100] + 1e-3, a[:100] + np.float32(1e-3) + 1e-7, a[100:200], a[100:200]])
    b = rng.permutation(np.concatenate([b, rng.standard_normal((50, 64)).astype(np.float32)]))
    exact = ((a[:, None, :].astype(np.float64) - b[None].astype(np.float64)) ** 2).sum(2)
    order = np.argsort(exact, axis=1, kind="stable")
    results = [match(a, b, ratio=1.0, threads=t) for t in (1, 2, 3)]
    for r in results[1:]:
        for field in ("idx_a", "idx_b", "distance", "ratio"):
            assert np.array_equal(getattr(r, field), getattr(results[0], field))
    r = results[0]
    assert np.array_equal(r.idx_b, order[r.idx_a, 0])
    rows = np.arange(len(a))
    first, second = exact[rows, order[:, 0]], exact[rows, order[:, 1]]
    np.testing.assert_allclose(r.distance, np.sqrt(first[r.idx_a]), rtol=1e-6)
    tied = first == second  # a duplicated row of b is the nearest
    assert tied[100:200].all() and not set(r.idx_a.tolist()) & set(np.flatnonzero(tied).tolist())
    assert set(range(100)) <= set(r.idx_a.tolist())  # one ulp apart is no tie
    with pytest.raises(ValueError, match="threads"):
        match(a, b, threads=0)


def test_mutual_matching_is_a_subset(photos: dict) -> None:
    det = Detector("sift", 1000)
    img = photos["coffee"]
    warped = cv2.warpPerspective(img, _known_homography(img.shape, 5, 1.0), img.shape[::-1])
    a, b = det.detect_and_describe(img), det.detect_and_describe(warped)
    plain = match(a.descriptors, b.descriptors)
    mutual = match(a.descriptors, b.descriptors, mutual=True)
    pairs = set(zip(plain.idx_a.tolist(), plain.idx_b.tolist(), strict=True))
    assert 0 < len(mutual) <= len(plain)
    assert set(zip(mutual.idx_a.tolist(), mutual.idx_b.tolist(), strict=True)) <= pairs


def test_laplacian_sign_keeps_opposite_blobs_apart() -> None:
    # a0's nearest neighbour is b0, but b0 has the other sign: with the signs a0 must match
    # b1 (the nearest of its own sign) and the ratio is computed among same-sign rows only.
    a = np.array([[1.0, 0.0, 0.0], [0.0, 1.0, 0.0]], np.float32)
    b = np.array([[1.0, 0.05, 0.0], [0.9, 0.3, 0.0], [0.0, 1.0, 0.1], [0.0, 0.0, 1.0]], np.float32)
    plain = match(a, b, ratio=1.0)
    assert dict(zip(plain.idx_a.tolist(), plain.idx_b.tolist(), strict=True))[0] == 0
    lap_a, lap_b = np.array([1, -1], np.int8), np.array([-1, 1, -1, 1], np.int8)
    signed = match(a, b, ratio=1.0, laplacian_a=lap_a, laplacian_b=lap_b)
    pairs = dict(zip(signed.idx_a.tolist(), signed.idx_b.tolist(), strict=True))
    assert pairs[0] == 1 and pairs[1] == 2
    assert np.all(lap_a[signed.idx_a] == lap_b[signed.idx_b])
    assert np.all(np.diff(signed.ratio) >= 0)
    with pytest.raises(ValueError, match="both"):
        match(a, b, laplacian_a=lap_a)
    with pytest.raises(ValueError, match="-1 and \\+1"):
        match(a, b, laplacian_a=np.array([0, 1]), laplacian_b=lap_b)
    with pytest.raises(ValueError, match="NaN"):
        match(np.full((2, 3), np.nan, np.float32), b)


def test_surf_matches_with_laplacian_are_mostly_right(photos: dict) -> None:
    det = Detector("surf", 800)
    img = photos["astronaut"]
    H = _known_homography(img.shape, 20, 0.9)
    warped = cv2.warpPerspective(img, H, img.shape[::-1])
    a, b = det.detect_and_describe(img), det.detect_and_describe(warped)
    m = match(a.descriptors, b.descriptors, laplacian_a=a.laplacian, laplacian_b=b.laplacian)
    mapped = cv2.perspectiveTransform(a.xy[m.idx_a][None].astype(np.float64), H)[0]
    correct = np.linalg.norm(mapped - b.xy[m.idx_b], axis=1) < 3
    assert len(m) > 150 and correct.mean() > 0.75
    plain = match(a.descriptors, b.descriptors)
    mapped = cv2.perspectiveTransform(a.xy[plain.idx_a][None].astype(np.float64), H)[0]
    plain_correct = np.linalg.norm(mapped - b.xy[plain.idx_b], axis=1) < 3
    assert correct.sum() >= plain_correct.sum()  # the sign only removes wrong candidates
    # Sorted best-first, the top of the list is cleaner than the rest: what PROSAC relies on.
    assert correct[:50].mean() >= correct.mean()


def test_pipeline_on_a_real_photo(photos: dict) -> None:
    img = photos["astronaut"]
    rgb = np.dstack([img] * 3)
    H_true = _known_homography(img.shape, -8.0, 1.1)
    current = cv2.warpPerspective(rgb, H_true, img.shape[::-1])
    pipe = FeaturePipeline(FeaturesConfig(), rgb)
    fm = pipe.process(current)
    assert fm.H is not None and int(fm.inlier.sum()) > 100
    assert _corner_error(fm.H, H_true, img.shape) < 2.0
    assert set(fm.timings_ms) == {"detect", "match", "estimate"}
    assert fm.stop_reason == "maximality"  # the default estimator is our PROSAC
    assert fm.estimator_stats["inliers"] == int(fm.inlier.sum())
    assert {"hypotheses", "models_verified", "n_star", "i_min"} <= set(fm.estimator_stats)


@pytest.mark.parametrize("threads", [1, 2, 3])
def test_parallel_parts_cover_every_index_once_largest_items_first(threads: int) -> None:
    import threading

    from vservo.shared.vision import parallel

    sizes = [7, 0, 240, 1, 60]
    seen: list[tuple[int, int, int]] = []
    names: set[str] = set()
    lock = threading.Lock()

    def work(i: int, lo: int, hi: int) -> None:
        with lock:
            seen.append((i, lo, hi))
            names.add(threading.current_thread().name)

    parallel.in_shares(sizes, threads, work)
    for i, n in enumerate(sizes):
        covered = sorted(r for j, lo, hi in seen if j == i for r in range(lo, hi))
        assert covered == list(range(n)), (i, covered)
    parts_of = {i: sum(1 for j, *_ in seen if j == i) for i in range(len(sizes)) if sizes[i]}
    if threads == 1:
        assert parts_of == {0: 1, 2: 1, 3: 1, 4: 1} and names == {threading.main_thread().name}
    else:
        # the largest item in PARTS_PER_THREAD parts per thread, the others in proportion
        assert parts_of[2] == threads * parallel.PARTS_PER_THREAD and parts_of[3] == 1
        assert parts_of[4] == max(1, round(parts_of[2] * 60 / 240))
        assert seen[0][0] == 2  # parts are taken largest item first (its first parts: any thread)


def test_a_failing_part_raises_in_the_caller() -> None:
    from vservo.shared.vision import parallel

    def work(i: int, lo: int, hi: int) -> None:
        if lo == 0:
            raise ValueError("part failed")

    with pytest.raises(ValueError, match="part failed"):
        parallel.in_shares([100], 2, work)
