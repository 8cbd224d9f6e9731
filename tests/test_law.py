"""The control law on a point-only model, gains, saturation, pseudo-inverse, depths."""

from __future__ import annotations

import math
from typing import Literal

import numpy as np
import pytest

from vservo.deploy.catalogue import load_scenario
from vservo.shared.control.features import PointFeatures, m_estimator_weights
from vservo.shared.control.law import (
    ConvergenceMonitor,
    LawSettings,
    adaptive_gain,
    compute_command,
    damped_pinv,
)
from vservo.shared.control.servo import ServoController
from vservo.shared.geometry.camera import intrinsic_matrix, project
from vservo.shared.geometry.homography import (
    depths_from_homography,
    euclidean_homography,
    plane_depths,
)
from vservo.shared.geometry.kinematics import ground_to_camera, integrate_planar, saturate

# A planar grid of points 1 m ahead of the desired pose (ground frame: x, y down, z).
GRID = np.array([[x, y, 1.0] for x in (-0.3, -0.1, 0.1, 0.3) for y in (-0.25, 0.0, 0.25)])


def _features(pose: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    P = ground_to_camera(GRID, pose)
    return P[:, :2] / P[:, 2:3], P[:, 2]


@pytest.mark.parametrize("interaction", ["desired", "current", "mean"])
def test_point_model_converges_exponentially(
    interaction: Literal["current", "desired", "mean"],
) -> None:
    s_star, z_star = _features(np.zeros(3))
    pose = np.array([0.11, 0.13, 0.12])
    gain, dt = 1.0, 0.05
    settings = LawSettings(gain=gain, interaction=interaction, limits=(10.0, 10.0, 10.0))
    norms = []
    for _ in range(200):
        s, z = _features(pose)
        result = compute_command(PointFeatures(s, s_star, z, z_star), settings)
        norms.append(np.linalg.norm(result.error))
        pose = integrate_planar(pose, result.twist, dt)
    norms_a = np.array(norms)
    assert norms_a[-1] < 1e-3 * norms_a[0]
    assert np.all(np.diff(norms_a) < 0), "the error must decrease monotonically"
    np.testing.assert_allclose(pose, 0.0, atol=1e-4)
    # Near the goal L̂ is exact: the decay per step is exp(−λ·dt) (ė = −λe, eq. 5).
    ratio = norms_a[150] / norms_a[149]
    assert ratio == pytest.approx(math.exp(-gain * dt), rel=2e-3)


def test_unicycle_with_camera_offset_converges_laterally() -> None:
    s_star, z_star = _features(np.zeros(3))
    pose = np.array([0.08, -0.1, 0.05])
    offset = 0.2
    settings = LawSettings(
        gain=1.0,
        interaction="mean",
        model="unicycle",
        camera_offset_m=offset,
        limits=(1.0, 1.0, 2.0),
    )
    for _ in range(800):
        s, z = _features(pose)
        result = compute_command(PointFeatures(s, s_star, z, z_star), settings)
        pose = integrate_planar(pose, result.twist, 0.05)
    s0, z0 = _features(np.array([0.08, -0.1, 0.05]))
    first = compute_command(PointFeatures(s0, s_star, z0, z_star), settings).error
    assert np.linalg.norm(result.error) < 0.05 * np.linalg.norm(first)


def test_saturation_keeps_the_direction() -> None:
    twist = np.array([0.5, -0.1, 1.2])
    limits = np.array([0.25, 0.25, 0.6])
    out, scale = saturate(twist, limits)
    assert np.all(np.abs(out) <= limits + 1e-12)
    np.testing.assert_allclose(out / np.linalg.norm(out), twist / np.linalg.norm(twist))
    assert scale == pytest.approx(0.5)
    same, one = saturate(np.array([0.1, 0.1, 0.1]), limits)
    assert one == 1.0 and np.array_equal(same, [0.1, 0.1, 0.1])
    zero, nil = saturate(np.array([np.nan, 0.0, 1.0]), limits)
    assert nil == 0.0 and np.array_equal(zero, np.zeros(3))


def test_damped_pinv_bounds_ill_conditioned_matrices() -> None:
    L = np.array([[1.0, 0.0], [0.0, 1e-9], [0.0, 0.0]])
    plain, cond = damped_pinv(L, max_condition=1e12)
    assert cond == pytest.approx(1e9)
    assert np.abs(plain).max() == pytest.approx(1e9)
    damped, _ = damped_pinv(L, max_condition=1e3)
    assert np.all(np.isfinite(damped)) and np.abs(damped).max() < 1e3
    zeros, inf = damped_pinv(np.zeros((4, 3)), 1e4)
    assert inf == math.inf and not zeros.any()
    full = np.random.default_rng(0).normal(size=(6, 3))
    np.testing.assert_allclose(damped_pinv(full, 1e4)[0], np.linalg.pinv(full), atol=1e-12)


def test_degenerate_features_never_give_nan() -> None:
    s = np.zeros((3, 2))  # three identical points: L̂ has rank 2 at most
    result = compute_command(PointFeatures(s + 0.01, s, np.ones(3), np.ones(3)), LawSettings())
    assert np.all(np.isfinite(result.values))


def test_stacked_feature_sets_give_the_command_of_one_set() -> None:
    """The law only stacks features: two sets give what their union gives."""
    g = np.random.default_rng(5)
    s_star = g.uniform(-0.3, 0.3, (9, 2))
    s, z = s_star + g.normal(0, 0.02, (9, 2)), g.uniform(0.8, 1.2, 9)
    settings = LawSettings(interaction="mean", limits=(10.0, 10.0, 10.0))
    whole = compute_command(PointFeatures(s, s_star, z, z), settings)
    parts = [PointFeatures(s[a:b], s_star[a:b], z[a:b], z[a:b]) for a, b in ((0, 4), (4, 9))]
    stacked = compute_command(parts, settings)
    np.testing.assert_allclose(stacked.values, whole.values, atol=1e-15)
    np.testing.assert_array_equal(stacked.error, whole.error)


def test_mismatched_shapes_raise() -> None:
    with pytest.raises(ValueError, match="same"):
        PointFeatures(np.zeros((3, 2)), np.zeros((4, 2)), np.ones(3), np.ones(4))


def test_adaptive_gain_limits() -> None:
    assert adaptive_gain(0.0, 2.0, 0.5, 30.0) == pytest.approx(2.0)
    assert adaptive_gain(1e6, 2.0, 0.5, 30.0) == pytest.approx(0.5)
    # slope at zero is −λ'0
    eps = 1e-7
    slope = (adaptive_gain(eps, 2.0, 0.5, 30.0) - 2.0) / eps
    assert slope == pytest.approx(-30.0, rel=1e-4)


def test_depths_from_the_homography_match_the_geometry() -> None:
    sc = load_scenario("paper-exp1")
    K = intrinsic_matrix(sc.camera)
    pose = np.array([0.1, -0.2, 0.15])
    P_star = ground_to_camera(GRID, np.zeros(3))
    P = ground_to_camera(GRID, pose)
    H, _ = __import__("cv2").findHomography(project(P_star, K), project(P, K))
    He = euclidean_homography(H, K)
    assert He is not None
    s_star = P_star[:, :2] / P_star[:, 2:3]
    z_star = plane_depths(s_star, np.array([0.0, 0.0, 1.0]), 1.0)
    np.testing.assert_allclose(z_star, 1.0)
    np.testing.assert_allclose(depths_from_homography(He, s_star, z_star), P[:, 2], rtol=1e-6)
    assert euclidean_homography(np.full((3, 3), np.nan), K) is None


def test_servo_reports_lost_with_few_inliers() -> None:
    servo = ServoController(load_scenario("paper-exp1"))
    pts = np.random.default_rng(1).uniform(0, 400, (10, 2)).astype(np.float32)
    out = servo.step(pts, pts + 1, np.array([True] * 3 + [False] * 7), np.eye(3))
    assert out.status == "lost" and not out.values.any() and "3 inliers" in out.reason
    out = servo.step(pts, pts, np.ones(10, bool), None)
    assert out.status == "lost"


def test_convergence_needs_consecutive_frames() -> None:
    m = ConvergenceMonitor(0.5, 3)
    assert [m.update(v) for v in (0.4, 0.3, None, 0.2, 0.1, 0.1)] == [
        False,
        False,
        False,
        False,
        False,
        True,
    ]


def test_m_estimator_weights_downweight_outlying_residuals() -> None:
    r = np.array([0.3, 0.5, 0.4, 0.6, 0.5, 12.0])
    assert np.array_equal(m_estimator_weights(r, "none"), np.ones(6))
    h = m_estimator_weights(r, "huber")
    assert np.all(h[:5] == 1.0) and 0 < h[5] < 0.2
    t = m_estimator_weights(r, "tukey")
    assert np.all(t[:5] > 0.9) and t[5] == 0.0
    with pytest.raises(ValueError, match="weighting"):
        m_estimator_weights(r, "cauchy")


def test_a_zero_weight_feature_does_not_move_the_command() -> None:
    g = np.random.default_rng(4)
    s_star = g.uniform(-0.3, 0.3, (8, 2))
    s = s_star + np.array([0.02, -0.01])
    bad = s.copy()
    bad[7] += [0.5, 0.5]  # a surviving mismatch
    z = np.full(8, 1.0)
    settings = LawSettings(limits=(10.0, 10.0, 10.0))
    clean = compute_command(PointFeatures(s[:7], s_star[:7], z[:7], z[:7]), settings)
    dragged = compute_command(PointFeatures(bad, s_star, z, z), settings)
    weights = np.array([1.0] * 7 + [0.0])
    robust = compute_command(PointFeatures(bad, s_star, z, z, weights), settings)
    np.testing.assert_allclose(robust.values, clean.values, atol=1e-12)
    assert np.linalg.norm(dragged.values - clean.values) > 1e-3
    with pytest.raises(ValueError, match="weights"):
        compute_command(PointFeatures(bad, s_star, z, z, np.ones(3)), settings)


def test_transferred_features_follow_the_homography_not_the_matches() -> None:
    import dataclasses

    from vservo.deploy.catalogue import load_scenario
    from vservo.shared.control.servo import ServoController

    sc = load_scenario("paper-exp1")
    sc = dataclasses.replace(sc, control=dataclasses.replace(sc.control, features="transferred"))
    servo = ServoController(sc)
    H = np.array([[1.0, 0.0, 10.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]])  # 10 px to the right
    g = np.random.default_rng(1)
    des = g.uniform(100, 500, (40, 2)).astype(np.float32)
    cur = des + g.normal(0, 30, (40, 2)).astype(np.float32)  # matches that disagree with H
    out = servo.step(des, cur, np.ones(40, bool), H)
    assert out.status == "ok" and out.n_features == len(servo.grid_xy) == 25
    assert out.mean_px == pytest.approx(10.0)
