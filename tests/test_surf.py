"""SURF of our own: the invariants of spec §6 on real photographs, and bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from vservo.deploy.bench.evaluation import score_pair
from vservo.shared.vision.surf import (
    SurfKeypoints,
    SurfParams,
    describe,
    detect,
    detect_and_describe,
    warm_up,
)


@pytest.fixture(scope="module")
def photo() -> np.ndarray:
    import skimage.data
    from skimage.color import rgb2gray

    grey = (rgb2gray(skimage.data.astronaut()) * 255).round().astype(np.uint8)
    # Sides 16k + 1: every octave's sampling grid (steps 2…16) maps onto itself under rot90.
    return np.ascontiguousarray(grey[:497, :369])


def test_detections_are_sorted_normalised_and_many(photo: np.ndarray) -> None:
    f = detect_and_describe(photo)
    assert 200 < len(f) < 3000
    assert np.all(np.diff(f.response) <= 0)
    assert set(np.unique(f.laplacian)) <= {-1, 1}
    np.testing.assert_allclose(np.linalg.norm(f.descriptors, axis=1), 1.0, atol=1e-5)
    assert f.descriptors.shape[1] == 64 and f.xy.dtype == np.float32
    capped = detect(photo, SurfParams(max_features=100))
    np.testing.assert_array_equal(capped.xy, f.xy[:100])
    assert detect_and_describe(photo, SurfParams(extended=True)).descriptors.shape[1] == 128


def test_detections_follow_a_90_degree_rotation(photo: np.ndarray) -> None:
    """Box filters are symmetric under 90° rotations: np.rot90 maps (x, y) to (y, W−1−x)."""
    h, w = photo.shape
    a = detect(photo, SurfParams(max_features=300))
    b = detect(np.rot90(photo), SurfParams(max_features=400))
    mapped = np.column_stack([a.xy[:, 1], w - 1 - a.xy[:, 0]])
    dist = np.linalg.norm(mapped[:, None, :] - b.xy[None, :, :], axis=2)
    nearest = dist.argmin(axis=1)
    hit = dist[np.arange(len(a)), nearest] < 0.5
    assert hit.mean() > 0.95
    np.testing.assert_allclose(b.scale[nearest[hit]], a.scale[hit], rtol=1e-4)


def test_descriptors_ignore_brightness_and_contrast(photo: np.ndarray) -> None:
    img = photo.astype(np.float64) / 255.0 * 0.6 + 0.1  # stays inside [0, 1]
    kp = detect(photo, SurfParams(max_features=200))
    h, w = photo.shape
    reach = 15 * kp.scale  # the descriptor's rotated 20s window and the 6s + 2s orientation disc
    away = (
        (kp.xy[:, 0] > reach)
        & (kp.xy[:, 0] < w - 1 - reach)
        & (kp.xy[:, 1] > reach)
        & (kp.xy[:, 1] < h - 1 - reach)
    )
    kp = SurfKeypoints(kp.xy[away], kp.scale[away], kp.response[away], kp.laplacian[away])
    assert len(kp) > 50
    base = describe(photo, kp)
    changed = describe(img, kp)
    # Haar responses scale with contrast and ignore an offset, up to the integral image's
    # rounding: that can flip an orientation whose two best windows tie (1 point in 144 here).
    same = np.abs(changed.angle - base.angle) < 1e-4
    assert same.mean() > 0.97
    np.testing.assert_allclose(changed.descriptors[same], base.descriptors[same], atol=1e-4)
    upright = SurfParams(upright=True)
    np.testing.assert_allclose(
        describe(img, kp, upright).descriptors, describe(photo, kp, upright).descriptors, atol=1e-4
    )


@pytest.mark.parametrize("sigma", [3.5, 6.0, 10.0])
def test_a_blob_is_found_at_its_centre_and_a_scale_proportional_to_its_size(sigma: float) -> None:
    """A bright Gaussian blob of σ0 is found at its centre, with s = 1.2·L/9 ≈ 0.72·σ0 here
    (measured: 0.724, 0.704, 0.743 for σ0 = 3.5, 6, 10); the detected scale is covariant with
    the blob's. Blobs with σ0 < 2.8 peak below the smallest searched filter (L = 15). The
    centre sits on a sample of every octave's grid (160 = 10·16): a peak exactly half-way
    between samples in x, y and scale is lost, here as in the reference implementations (the
    quadratic fit lands more than one sample away)."""
    y, x = np.mgrid[0:321, 0:321]
    blob = 0.2 + 0.6 * np.exp(-((x - 160.0) ** 2 + (y - 160.0) ** 2) / (2 * sigma**2))
    kp = detect(blob, SurfParams(threshold=1e-5))
    assert len(kp) >= 1
    assert np.linalg.norm(kp.xy[0] - [160, 160]) < 0.5
    assert kp.scale[0] / sigma == pytest.approx(0.72, rel=0.1)
    assert kp.laplacian[0] == -1  # a bright blob: negative trace of the Hessian


def test_matching_survives_rotation_on_a_real_photo(photo: np.ndarray) -> None:
    h, w = photo.shape
    H = np.vstack([cv2.getRotationMatrix2D((w / 2, h / 2), 30, 1.0), [0, 0, 1]])
    warped = cv2.warpPerspective(photo, H, (w, h))
    a = detect_and_describe(photo, SurfParams(max_features=600))
    b = detect_and_describe(warped, SurfParams(max_features=600))
    pairs = cv2.BFMatcher().knnMatch(a.descriptors, b.descriptors, k=2)
    good = [m for m, n in pairs if m.distance < 0.8 * n.distance]
    src = a.xy[[m.queryIdx for m in good]].astype(np.float64)
    dst = b.xy[[m.trainIdx for m in good]].astype(np.float64)
    correct = np.linalg.norm(cv2.perspectiveTransform(src[None], H)[0] - dst, axis=1) < 3
    assert len(good) > 100 and correct.mean() > 0.7
    upright = detect_and_describe(photo, SurfParams(upright=True, max_features=50))
    assert not upright.angle.any()


@pytest.mark.parametrize(
    ("image", "message"),
    [
        (np.zeros((64, 64, 3), np.uint8), "2-D grey image"),
        (np.zeros((16, 64), np.uint8), "too small"),
        (np.zeros((0, 0), np.uint8), "too small"),
        (np.zeros(64, np.uint8), "2-D grey image"),
        (np.zeros((64, 64), bool), "uint8 or float"),
        (np.zeros((64, 64), np.int32), "uint8 or float"),
        (np.full((64, 64), np.nan), "NaN"),
        (np.full((64, 64), 2.0), r"\[0, 1\]"),
    ],
)
def test_bad_input_raises_value_error(image: np.ndarray, message: str) -> None:
    with pytest.raises(ValueError, match=message):
        detect_and_describe(image)


def test_bad_params_raise() -> None:
    with pytest.raises(ValueError, match="n_scales"):
        SurfParams(n_scales=2)
    with pytest.raises(ValueError, match="threshold"):
        SurfParams(threshold=float("nan"))


@pytest.mark.parametrize(
    "params",
    [SurfParams(), SurfParams(extended=True), SurfParams(upright=True, initial_step=2)],
    ids=["default", "extended", "upright-step2"],
)
@pytest.mark.parametrize("angle", [0.0, 30.0])
def test_numba_path_agrees_with_numpy_path(
    photo: np.ndarray, params: SurfParams, angle: float
) -> None:
    h, w = photo.shape
    img = cv2.warpAffine(photo, cv2.getRotationMatrix2D((w / 2, h / 2), angle, 1.0), (w, h))
    fast = detect_and_describe(img, params, engine="numba")
    ref = detect_and_describe(img, params, engine="numpy")
    assert len(fast) == len(ref) > 100
    np.testing.assert_allclose(fast.xy, ref.xy, atol=1e-4)
    np.testing.assert_allclose(fast.scale, ref.scale, rtol=1e-5)
    np.testing.assert_allclose(fast.response, ref.response, rtol=1e-5)
    np.testing.assert_array_equal(fast.laplacian, ref.laplacian)
    # Both sum the same samples in the same order; allow a rare tie between two windows.
    same = np.abs(fast.angle - ref.angle) < 1e-5
    assert same.mean() > 0.99
    np.testing.assert_allclose(fast.descriptors[same], ref.descriptors[same], atol=1e-5)


def _compiled() -> dict[str, set[object]]:
    """The signatures each numba kernel of SURF has been compiled (or loaded from the cache)
    for so far."""
    from numba.core.registry import CPUDispatcher

    from vservo.shared.vision import _surf_jit

    kernels = {n: k for n, k in vars(_surf_jit).items() if isinstance(k, CPUDispatcher)}
    return {n: set(k.signatures) for n, k in kernels.items()}


def test_warm_up_makes_the_kernels_ready(photo: np.ndarray) -> None:
    """After ``warm_up`` a real photograph, as bytes or as floats, runs on kernels that are all
    ready: the call compiles nothing new."""
    warm_up()
    ready = _compiled()
    # The kernels called from Python (the others are compiled into them).
    called = {"integral", "hessian_octave", "local_maxima", "refine", "orientation", "descriptors"}
    assert called <= {n for n, s in ready.items() if s}
    detect_and_describe(photo)
    detect_and_describe(photo.astype(np.float64) / 255.0, SurfParams(upright=True))
    assert _compiled() == ready
    with pytest.raises(ValueError, match="unknown SURF engine"):
        detect(np.zeros((64, 64), np.uint8), engine="cuda")  # type: ignore[arg-type]


# Floors for the mean over astronaut and camera at 640×480 (the benchmark's warps), about
# 15 % under what `vservo bench features --photos astronaut camera --detectors surf`
# measured: (repeatability, matching score). Every pair must also give its homography.
QUALITY_FLOORS = {
    "rotation": (0.54, 0.46),
    "scale": (0.48, 0.42),
    "perspective": (0.46, 0.40),
    "illumination": (0.73, 0.66),
    "blur": (0.52, 0.35),
    "noise": (0.60, 0.51),
    "jpeg": (0.73, 0.71),
    "defocus": (0.56, 0.45),
    "motion": (0.51, 0.34),
}


@pytest.mark.slow
def test_repeatability_and_matching_score_on_real_photos_stay_above_floors() -> None:
    from vservo.deploy.bench.photos import detectors, photo_pairs

    extract = detectors()["surf"]
    by_family: dict[str, list] = {}
    for p in photo_pairs(seed=0, names=("astronaut", "camera")):
        xa, da = extract(p.a)
        xb, db = extract(p.b)
        s = score_pair(xa, da, xb, db, p.H, p.a.shape, p.b.shape)
        assert s.homography_ok, (p.source, p.family, p.name, s)
        by_family.setdefault(p.family, []).append((s.repeatability, s.matching_score))
    assert set(by_family) == set(QUALITY_FLOORS)
    for family, (rep_floor, score_floor) in QUALITY_FLOORS.items():
        rep, score = np.mean(by_family[family], axis=0)
        assert rep >= rep_floor, (family, rep)
        assert score >= score_floor, (family, score)


def test_threads_give_the_same_features(photo: np.ndarray) -> None:
    one = detect_and_describe(photo, SurfParams(max_features=800))
    two = detect_and_describe(photo, SurfParams(max_features=800, threads=2))
    for field in ("xy", "scale", "response", "laplacian", "angle", "descriptors"):
        np.testing.assert_array_equal(getattr(one, field), getattr(two, field))
    with pytest.raises(ValueError, match="threads"):
        SurfParams(threads=0)


@pytest.mark.parametrize("engine", ["numba", "numpy"])
def test_a_uint8_image_is_the_float_image_of_its_levels(photo: np.ndarray, engine: str) -> None:
    # The integral image divides each uint8 level by 255 as it sums: the same integral image
    # as the float image photo / 255, hence the same features, bit for bit.
    params = SurfParams(max_features=800)
    levels = detect_and_describe(photo, params, engine=engine)  # type: ignore[arg-type]
    floats = detect_and_describe(photo / 255.0, params, engine=engine)  # type: ignore[arg-type]
    assert len(levels) > 100
    for field in ("xy", "scale", "response", "laplacian", "angle", "descriptors"):
        np.testing.assert_array_equal(getattr(levels, field), getattr(floats, field))


def test_orientation_directions_follow_atan2() -> None:
    from vservo.shared.vision import _surf_jit, _surf_numpy

    rng = np.random.default_rng(5)
    dx = rng.normal(size=5000) * rng.choice([1e-3, 1.0, 1e3], 5000)
    dy = rng.normal(size=5000)
    dx[:4], dy[:4] = [0.0, -1.0, 1.0, 0.0], [0.0, 0.0, -0.0, 2.0]
    truth = np.mod(np.arctan2(dy, dx), 2 * np.pi)
    fast = _surf_numpy.direction(dx, dy)
    assert np.all((fast >= 0) & (fast < 2 * np.pi))
    assert np.abs(fast - truth).max() < 0.0016
    assert fast[0] == 0.0 and np.isclose(fast[1], np.pi) and np.isclose(fast[3], np.pi / 2)
    kernel = np.array([_surf_jit.direction(x, y) for x, y in zip(dx, dy, strict=True)])
    # One polynomial in both engines; the kernel's fused multiply-adds round the last bit.
    np.testing.assert_allclose(kernel, fast, rtol=0, atol=1e-14)


@pytest.mark.parametrize("step", [1, 2, 4])
@pytest.mark.slow
def test_hessian_kernels_give_the_numpy_maps_bit_for_bit(photo: np.ndarray, step: int) -> None:
    # Each layer read contiguously (step 1; the integral image's halves at step 2) or through
    # strided views, and det_at's single samples (the outer layers): the numpy path's values.
    from vservo.shared.vision import _surf_jit, _surf_numpy
    from vservo.shared.vision.surf import HESSIAN_WEIGHT, _image, _Integral

    ii = _Integral(_image(photo), 60, _surf_jit, halves=True)
    assert ii.halves is not None
    for p in (0, 1):
        np.testing.assert_array_equal(
            ii.halves[p, :, : (ii.ii.shape[1] - p + 1) // 2], ii.ii[:, p::2]
        )
    sides = np.array([15, 27, 39, 51])
    ny, nx = (ii.h + step - 1) // step, (ii.w + step - 1) // step
    ways = {"ii": ii.ii[None]}  # contiguous at step 1, strided views beyond
    if step == 2:
        ways["halves"] = ii.halves
    rng = np.random.default_rng(0)
    ys, xs = rng.integers(0, ny, 50), rng.integers(0, nx, 50)
    for k, side in enumerate(sides):
        want_det, want_sign = np.empty((4, ny, nx)), np.empty((4, ny, nx), np.int8)
        _surf_numpy.hessian_octave(
            ii.ii,
            ii.ii[None],
            ii.pad,
            sides,
            step,
            HESSIAN_WEIGHT,
            want_det,
            want_sign,
            k,
            k + 1,
            0,
            ny,
        )
        want_det, want_sign = want_det[k], want_sign[k]
        for name, view in ways.items():
            det, sign = np.empty((4, ny, nx)), np.empty((4, ny, nx), np.int8)
            _surf_jit.hessian_octave(
                ii.ii, view, ii.pad, sides, step, HESSIAN_WEIGHT, det, sign, k, k + 1, 0, ny
            )
            np.testing.assert_array_equal(det[k], want_det, err_msg=name)
            np.testing.assert_array_equal(sign[k], want_sign, err_msg=name)
        got = [
            _surf_jit.det_at(ii.ii, ii.pad, int(side), step, HESSIAN_WEIGHT, y, x)
            for y, x in zip(ys, xs, strict=True)
        ]
        np.testing.assert_array_equal(got, want_det[ys, xs])
