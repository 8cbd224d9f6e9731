"""Interaction matrices and kinematics against finite differences of the projection."""

from __future__ import annotations

import numpy as np
import pytest

from vservo.shared.control.interaction import planar3_interaction, point_interaction
from vservo.shared.geometry.kinematics import (
    camera_twist,
    ground_to_camera,
    integrate_planar,
    unicycle_jacobian,
)


def _rotation(axis_angle: np.ndarray) -> np.ndarray:
    theta = np.linalg.norm(axis_angle)
    if theta == 0:
        return np.eye(3)
    k = axis_angle / theta
    K = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * K + (1 - np.cos(theta)) * K @ K


def _project(P: np.ndarray) -> np.ndarray:
    return P[:, :2] / P[:, 2:3]


def test_six_dof_matches_finite_differences() -> None:
    rng = np.random.default_rng(7)
    P = np.column_stack([rng.uniform(-0.5, 0.5, (20, 2)), rng.uniform(0.5, 3.0, 20)])
    L = point_interaction(_project(P), P[:, 2])
    dt = 1e-6
    for i in range(6):
        V = np.zeros(6)
        V[i] = 1.0
        # The camera moves with twist V for dt: a static point's coordinates in the new
        # camera frame are R(ω dt)ᵀ (P − v dt).
        R = _rotation(V[3:] * dt)
        P_new = (P - V[:3] * dt) @ R  # row vectors: (Rᵀ p)ᵀ = pᵀ R
        numeric = (_project(P_new) - _project(P)).reshape(-1) / dt
        np.testing.assert_allclose(L[:, i], numeric, rtol=1e-4, atol=1e-5)


def test_planar3_keeps_vx_vz_wy_with_the_derived_signs() -> None:
    xy = np.array([[0.1, -0.2], [-0.3, 0.25]])
    L = planar3_interaction(xy, np.array([1.0, 2.0]))
    assert L.shape == (4, 3)
    # Lx = [-1/Z, x/Z, -(1+x²)], Ly = [0, y/Z, -xy]: the paper prints +1/Z (eq. 15).
    np.testing.assert_allclose(L[0], [-1.0, 0.1, -(1 + 0.01)])
    np.testing.assert_allclose(L[1], [0.0, -0.2, 0.02])
    np.testing.assert_allclose(L[2], [-0.5, -0.15, -(1 + 0.09)])


def test_planar3_matches_the_simulator_kinematics() -> None:
    """ṡ predicted by L·(vx, vz, ωy) equals the motion of the projection when the simulator
    integrates the same twist."""
    rng = np.random.default_rng(3)
    ground = np.column_stack(
        [rng.uniform(-0.4, 0.4, 15), rng.uniform(-0.3, 0.3, 15), np.full(15, 1.2)]
    )
    pose = np.array([0.05, -0.1, 0.1])
    twist = np.array([0.03, -0.05, 0.2])
    dt = 1e-6
    P0 = ground_to_camera(ground, pose)
    P1 = ground_to_camera(ground, integrate_planar(pose, twist, dt))
    numeric = (_project(P1) - _project(P0)).reshape(-1) / dt
    predicted = planar3_interaction(_project(P0), P0[:, 2]) @ twist
    np.testing.assert_allclose(predicted, numeric, rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("offset", [0.0, 0.15, -0.1])
def test_unicycle_map_matches_a_rigid_body_turning_about_its_axle(offset: float) -> None:
    """Camera l ahead of the axle: turning in place moves the camera sideways by l·ω."""
    v, w, dt = 0.2, 0.5, 1e-6
    J = unicycle_jacobian(offset)
    twist = J @ np.array([v, w])
    # The axle sits l behind the camera: it moves straight ahead at v while the body turns.
    pose = np.array([0.0, 0.0, 0.3])
    axle = pose[:2] - offset * np.array([np.sin(pose[2]), np.cos(pose[2])])
    heading = pose[2] + w * dt
    axle_new = axle + v * dt * np.array([np.sin(pose[2]), np.cos(pose[2])])
    camera_new = axle_new + offset * np.array([np.sin(heading), np.cos(heading)])
    simulated = integrate_planar(pose, twist, dt)
    np.testing.assert_allclose(simulated[:2], camera_new, atol=1e-12)
    np.testing.assert_allclose(camera_twist("unicycle", np.array([v, w]), offset), twist)


@pytest.mark.slow
def test_integration_is_exact_for_constant_twists() -> None:
    pose = np.array([0.1, -0.2, 0.3])
    twist = np.array([0.1, 0.2, -0.7])
    exact = integrate_planar(pose, twist, 1.0)
    fine = pose.copy()
    for _ in range(20000):
        fine = integrate_planar(fine, twist * 0 + twist, 1.0 / 20000)
    np.testing.assert_allclose(exact, fine, atol=1e-9)
    # Euler steps converge to the same answer.
    euler = pose.copy()
    n = 200000
    for _ in range(n):
        x, z, th = euler
        euler = (
            euler
            + np.array(
                [
                    twist[0] * np.cos(th) + twist[1] * np.sin(th),
                    -twist[0] * np.sin(th) + twist[1] * np.cos(th),
                    twist[2],
                ]
            )
            / n
        )
    np.testing.assert_allclose(exact, euler, atol=1e-5)


def test_bad_points_raise() -> None:
    with pytest.raises(ValueError, match="depths must be > 0"):
        point_interaction(np.zeros((2, 2)), np.array([1.0, -1.0]))
    with pytest.raises(ValueError, match="finite"):
        point_interaction(np.array([[np.nan, 0.0]]), 1.0)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        point_interaction(np.zeros((3, 3)), 1.0)
