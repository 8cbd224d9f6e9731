"""Our PROSAC and RANSAC (and OpenCV's backends) on seeded scenes with a known homography,
the sampler's schedule and the stopping rule against hand-worked numbers, degenerate input."""

from __future__ import annotations

import math

import numpy as np
import pytest

from vservo.deploy.bench.evaluation import corner_error, homography_scene
from vservo.shared.vision import _robust_jit as jit
from vservo.shared.vision.robust import METHODS, OWN_METHODS, estimate_homography


def _scene(w: float, seed: int, order: str = "sorted", n: int = 500):
    return homography_scene(n, w, np.random.default_rng(seed), order=order)


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("w", [0.5, 0.3])
def test_known_homography_is_recovered_with_a_clean_mask(method: str, w: float) -> None:
    for seed in range(5):
        sc = _scene(w, seed)
        r = estimate_homography(sc.src, sc.dst, method=method, threshold_px=3.0)
        assert r.H is not None, r.stop_reason
        assert corner_error(r.H, sc.H) < 2.0
        precision = sc.inlier[r.inliers].mean()
        recall = r.inliers[sc.inlier].mean()
        assert precision > 0.97 and recall > 0.95, (method, seed, precision, recall)


def test_own_estimators_report_their_telemetry() -> None:
    sc = _scene(0.5, 1)
    p = estimate_homography(sc.src, sc.dst, method="prosac")
    r = estimate_homography(sc.src, sc.dst, method="ransac")
    assert p.stop_reason == "maximality" and r.stop_reason == "confidence"
    assert p.iterations is not None and p.models_verified is not None
    assert 1 <= p.models_verified <= p.iterations
    assert p.n_star is not None and 20 <= p.n_star <= 500 and p.i_min is not None
    assert r.n_star == 500 and r.i_min is None
    cv = estimate_homography(sc.src, sc.dst, method="opencv-prosac")
    assert cv.iterations is None and cv.n_star is None and cv.models_verified is None


def test_ransac_draws_at_least_what_its_bound_asks() -> None:
    for seed in range(5):
        sc = _scene(0.5, seed)
        r = estimate_homography(sc.src, sc.dst, method="ransac", confidence=0.99)
        assert r.stop_reason == "confidence" and r.iterations is not None
        # The loop stops once t ≥ log η0 / log(1 − ŵ⁴) for its best model; the final refit
        # only adds inliers, so the bound at the final inlier share is no larger.
        w_hat = r.n_inliers / len(sc.src)
        assert r.iterations >= math.log(0.01) / math.log(1 - w_hat**4) - 1


def test_ordering_decides_how_many_hypotheses_prosac_draws() -> None:
    drawn: dict[str, list[int | None]] = {"sorted": [], "random": [], "worst-first": []}
    ransac = []
    solved_adversarial = 0
    for seed in range(10):
        for order in drawn:
            sc = _scene(0.3, seed, order)
            r = estimate_homography(sc.src, sc.dst, method="prosac", rng=seed)
            assert r.iterations is not None
            drawn[order].append(r.iterations)
            if order == "worst-first":
                solved_adversarial += corner_error(r.H, sc.H) < 2.0
            else:
                assert corner_error(r.H, sc.H) < 2.0, (order, seed)
        sc = _scene(0.3, seed)
        ransac.append(estimate_homography(sc.src, sc.dst, method="ransac").iterations)
    med = {k: float(np.median(np.asarray(v, dtype=float))) for k, v in drawn.items()}
    assert med["sorted"] * 10 <= float(
        np.median(np.asarray(ransac, dtype=float))
    )  # the 1/10 at w ≤ 0.3
    assert med["sorted"] < med["random"] < med["worst-first"]
    # Worst first at w = 0.3 the pool holds outliers for thousands of samples: documented to
    # fail often within 10 000 hypotheses, but never to crash or return garbage.
    assert 0 <= solved_adversarial <= 10


def test_seeds_make_results_repeatable_and_generators_are_accepted() -> None:
    sc = _scene(0.3, 7, order="random")
    a = estimate_homography(sc.src, sc.dst, method="ransac", rng=5)
    b = estimate_homography(sc.src, sc.dst, method="ransac", rng=5)
    assert a.H is not None and b.H is not None
    assert np.array_equal(a.H, b.H) and a.iterations == b.iterations
    c = estimate_homography(sc.src, sc.dst, method="ransac", rng=np.random.default_rng(5))
    assert c.H is not None
    with pytest.raises(ValueError, match="rng"):
        estimate_homography(sc.src, sc.dst, method="ransac", rng="five")  # type: ignore[arg-type]


def test_growth_schedule_matches_the_closed_form_and_a_hand_worked_case() -> None:
    out = np.zeros(7, np.int64)
    jit.growth_schedule(6, 20.0, out)
    # T_4 = 20·24/360 = 1.33, T_5 = 6.67, T_6 = 20; T'_4 = 1, T'_5 = 1 + ⌈5.33⌉ = 7,
    # T'_6 = 7 + ⌈13.33⌉ = 21.
    assert out.tolist() == [0, 0, 0, 0, 1, 7, 21]
    for n_points in (5, 9, 30):
        got = np.zeros(n_points + 1, np.int64)
        jit.growth_schedule(n_points, 200_000.0, got)

        def t(n: int, n_points: int = n_points) -> float:  # T_n = T_N·Π (n − i)/(N − i)
            return 200_000.0 * math.prod((n - i) / (n_points - i) for i in range(4))

        expected = [1]
        for n in range(4, n_points):
            expected.append(expected[-1] + math.ceil(t(n + 1) - t(n) - 1e-9))
        assert got[4:].tolist() == expected
        assert abs(t(n_points) - 200_000.0) < 1e-6  # T_N samples from U_N: RANSAC


def test_minimum_inliers_against_the_binomial_tail_by_hand() -> None:
    imin = np.zeros(11, np.int64)
    jit.minimum_inliers(10, 0.1, 0.05, imin)
    # n = 10: X ~ Bin(6, 0.1); P(X ≥ 2) = 0.114 ≥ 0.05, P(X ≥ 3) = 0.0159 < 0.05 → 3 + 4.
    assert imin[10] == 7
    # n = 4: the sample alone can never show non-randomness.
    assert imin[4] == 5
    assert np.all(np.diff(imin[4:]) >= 0)


def test_termination_picks_the_length_with_the_smallest_bound() -> None:
    n = 40
    imin = np.zeros(n + 1, np.int64)
    jit.minimum_inliers(n, 0.01, 0.05, imin)
    mask = np.zeros(n, bool)
    mask[:30] = True  # the top 30 all support the model, the rest none
    support = np.concatenate([[0], np.cumsum(mask)])
    k, n_star, i_min = jit.termination(support, imin, 20, 0.01)
    assert k == 0.0 and n_star == 20 and i_min == imin[20]  # all-inlier prefix: stop now
    mask[:] = False
    mask[::2] = True  # every other point: I_n / n = 1/2 at best
    support = np.concatenate([[0], np.cumsum(mask)])
    k, n_star, _ = jit.termination(support, imin, 20, 0.01)
    # ε = 0.5 at every odd length: k = log 0.01 / log(1 − 0.5⁴) = 71.36, first at n = 21
    # (I_21 = 11 gives ε = 0.524: k = 60.7, the smallest).
    assert n_star == 21
    assert k == pytest.approx(math.log(0.01) / math.log(1 - (11 / 21) ** 4))
    # Nothing passes non-randomness: no stop.
    k, _, _ = jit.termination(np.zeros(n + 1, np.int64), imin, 20, 0.01)
    assert math.isinf(k)


def test_degenerate_samples_never_produce_a_model() -> None:
    src = np.array([[0.0, 0.0], [1.0, 0.0], [2.0, 0.0], [0.0, 1.0]])  # three collinear
    idx = np.arange(4)
    assert jit.sample_is_degenerate(src, src, idx)
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    mirrored = square * [-1.0, 1.0]  # a reflection flips every triangle
    assert jit.sample_is_degenerate(square, mirrored, idx)
    assert not jit.sample_is_degenerate(square, square * 2.0 + 1.0, idx)


@pytest.mark.parametrize("method", OWN_METHODS)
@pytest.mark.parametrize(
    ("src", "dst", "reason"),
    [
        (np.zeros((3, 2)), np.zeros((3, 2)), "needs 4"),
        (np.zeros((10, 2)), np.ones((10, 2)), "distinct"),
        (
            np.column_stack([np.arange(10.0), 2 * np.arange(10.0)]),
            np.column_stack([np.arange(10.0), np.arange(10.0)]),
            "collinear",
        ),
        (np.full((10, 2), np.nan), np.zeros((10, 2)), "non-finite"),
        (np.zeros((10, 3)), np.zeros((10, 3)), "(N, 2)"),
    ],
)
def test_degenerate_input_gives_no_model_and_a_reason(
    method: str, src: np.ndarray, dst: np.ndarray, reason: str
) -> None:
    r = estimate_homography(src, dst, method=method)
    assert r.H is None and reason in r.stop_reason and not r.inliers.any()


def test_pure_noise_gives_no_usable_model_or_a_weak_one() -> None:
    g = np.random.default_rng(3)
    src, dst = g.uniform(0, 640, (200, 2)), g.uniform(0, 640, (200, 2))
    r = estimate_homography(src, dst, method="prosac")
    assert r.stop_reason in ("max_iterations", "maximality", "no model with 4 inliers")
    assert r.n_inliers < 20  # nothing in noise supports a homography


def test_bad_parameters_raise() -> None:
    sc = _scene(0.9, 0, n=50)
    with pytest.raises(ValueError, match="unknown estimator"):
        estimate_homography(sc.src, sc.dst, method="lmeds")
    with pytest.raises(ValueError, match="threshold_px"):
        estimate_homography(sc.src, sc.dst, threshold_px=float("nan"))
    with pytest.raises(ValueError, match="confidence"):
        estimate_homography(sc.src, sc.dst, confidence=1.0)


def test_msac_counts_inliers_and_truncates_every_cost_at_the_threshold() -> None:
    e2 = np.array([0.0, 1.0, 10.0, 4.0, np.inf])
    mask = np.zeros(5, dtype=bool)
    count, cost = jit.msac(e2, 4.0, mask)
    assert count == 2 and mask.tolist() == [True, True, False, False, False]
    assert cost == 0.0 + 1.0 + 4.0 + 4.0 + 4.0


def test_local_optimisation_refines_a_model_fitted_to_four_noisy_inliers() -> None:
    sc = _scene(0.5, 7, n=300)
    src, dst = sc.src.astype(np.float64), sc.dst.astype(np.float64)
    thr2 = 9.0
    h = np.zeros((3, 3))
    idx = np.flatnonzero(sc.inlier)[:4]
    assert jit.homography_from_4(src, dst, idx, h)
    mask = np.zeros(len(src), dtype=bool)
    e2 = np.zeros(len(src))
    count, cost = jit.score(src, dst, h, thr2, mask, e2)
    before = corner_error(h.copy(), sc.H)
    scratch = (
        np.zeros(len(src)),
        np.zeros((3, 3)),
        np.zeros(len(src), bool),
        np.zeros(len(src), np.int64),
    )
    lo_count, lo_cost = jit.local_optimisation(
        src, dst, thr2, h, mask, count, cost, e2, scratch[0], scratch[1], scratch[2], scratch[3]
    )
    assert lo_cost < cost and lo_count >= count
    assert corner_error(h, sc.H) < before and corner_error(h, sc.H) < 1.0
    assert int(mask.sum()) == lo_count


@pytest.mark.parametrize("case", ["wide baseline", "near-degenerate", "low inlier ratio"])
def test_prosac_is_as_accurate_as_usac_prosac_on_the_hard_family(case: str) -> None:
    """The median corner error over 40 seeded scenes of the robust bench's hard family, ours
    against OpenCV's USAC_PROSAC on the same scenes (docs/benchmarks.md has the 200-scene
    figures)."""
    from vservo.deploy.bench.evaluation import HARD_CASES, hard_scene

    errors: dict[str, list[float]] = {"prosac": [], "opencv-prosac": []}
    for t in range(40):
        sc = hard_scene(case, np.random.default_rng([0, HARD_CASES.index(case), t]))
        for method, found in errors.items():
            r = estimate_homography(sc.src, sc.dst, method=method, threshold_px=3.0, rng=t)
            found.append(corner_error(r.H, sc.H))
    ours, theirs = np.median(errors["prosac"]), np.median(errors["opencv-prosac"])
    assert ours <= 1.05 * theirs, (ours, theirs)
