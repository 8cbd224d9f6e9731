"""The unicycle law (``shared.control.unicycle``) through the controller's own feature source:
each frame's homography is the true one of the target plane (from the projected target), the
robot integrates its commands exactly. The target's visible share is the ground truth's."""

from __future__ import annotations

import dataclasses
import math

import cv2
import numpy as np
import pytest

from vservo.deploy.catalogue import load_scenario
from vservo.shared.config import ConfigError, Scenario, scenario_from_toml, to_toml
from vservo.shared.control.features import PlanarPose
from vservo.shared.control.servo import ServoController
from vservo.shared.control.unicycle import polar
from vservo.shared.geometry.camera import (
    intrinsic_matrix,
    project,
    target_corners,
    visible_fraction,
)
from vservo.shared.geometry.homography import euclidean_homography, planar_pose
from vservo.shared.geometry.kinematics import ground_to_camera, integrate_planar
from vservo.shared.sim.robot import Robot

OFFSET = 0.1


def _scenario(start: tuple[float, float, float], offset: float = OFFSET) -> Scenario:
    sc = load_scenario("paper-exp1")
    return dataclasses.replace(
        sc,
        robot=dataclasses.replace(sc.robot, model="unicycle", camera_offset_m=offset),
        start=dataclasses.replace(sc.start, x_m=start[0], z_m=start[1], theta_rad=start[2]),
    )


def _plane_points(sc: Scenario) -> np.ndarray:
    """Points (64, 3) on the target in the ground frame."""
    hw, hh = sc.target.width_m / 2, sc.target.height_m / 2
    u, v = np.meshgrid(np.linspace(-hw, hw, 8), np.linspace(-hh, hh, 8))
    return np.column_stack([u.ravel(), v.ravel(), np.full(64, sc.target.distance_m)])


@dataclasses.dataclass
class Run:
    iterations: int
    pose: np.ndarray
    visible: np.ndarray  # the target's visible share at each frame
    path: np.ndarray  # (frames, 3) poses
    legs: list[str]


def drive(sc: Scenario, max_iterations: int = 300) -> Run:
    """Run the controller on exact homographies until it says converged."""
    servo = ServoController(sc)
    K = intrinsic_matrix(sc.camera)
    points = _plane_points(sc)
    desired = project(ground_to_camera(points, np.zeros(3)), K)
    pose = np.array([sc.start.x_m, sc.start.z_m, sc.start.theta_rad])
    robot = Robot(sc.robot, pose)
    corners = target_corners(sc.target)
    visible = [visible_fraction(ground_to_camera(corners, pose), sc.camera)]
    path = [pose.copy()]
    legs = []
    for k in range(max_iterations):
        current = project(ground_to_camera(points, robot.pose), K)
        H, _ = cv2.findHomography(desired, current)
        out = servo.step(desired, current, np.ones(len(points), bool), H)
        assert out.status == "ok", out.reason
        legs.append(getattr(servo.law, "leg", "ibvs"))
        if out.converged:
            return Run(k + 1, robot.pose, np.array(visible), np.array(path), legs)
        robot.step(robot.twist_for("unicycle", out.values), sc.run.dt_s)
        path.append(robot.pose.copy())
        visible.append(visible_fraction(ground_to_camera(corners, robot.pose), sc.camera))
    raise AssertionError(f"not converged in {max_iterations}: pose {robot.pose}, legs {legs[-5:]}")


STARTS = {
    "left": (-0.2, 0.0, 0.0),
    "right": (0.2, 0.0, 0.0),
    "left and closer": (-0.25, 0.2, 0.0),
    "right, farther, turned away": (0.25, -0.5, 0.3),
    "heading left": (0.0, 0.0, -0.25),
    "heading right": (0.0, 0.0, 0.25),
    "too far": (0.0, -0.4, 0.0),
    "too close": (0.0, 0.2, 0.0),
    "paper-exp1": (0.11, 0.13, 0.12),
}


@pytest.mark.parametrize("start", list(STARTS.values()), ids=list(STARTS))
def test_the_unicycle_reaches_the_pose_with_the_target_in_view(start: tuple) -> None:
    run = drive(_scenario(start))
    x, z, theta = run.pose
    assert abs(x) < 0.01 and abs(z) < 0.01 and abs(theta) < 0.01, run.pose
    visible = run.visible
    # The field-of-view constraint: the target's visible share never drops below the
    # smaller of where it started and half the target.
    assert visible.min() >= min(visible[0], 0.5) - 1e-9, (visible.min(), visible[0])
    if start[0] != 0.0 or start[2] != 0.0:
        assert "approach" in run.legs


def test_lateral_offsets_left_and_right_are_mirror_images() -> None:
    left, right = drive(_scenario(STARTS["left"])), drive(_scenario(STARTS["right"]))
    # The same path mirrored, up to the frame at which a leg or the convergence test flips
    # on a homography estimated to 1e-9.
    n = min(len(left.path), len(right.path))
    assert abs(len(left.path) - len(right.path)) <= 3
    np.testing.assert_allclose(left.path[:n] * [-1, 1, -1], right.path[:n], atol=5e-3)


def test_a_lateral_offset_with_no_room_backs_off_first() -> None:
    run = drive(_scenario(STARTS["left and closer"]))
    assert run.legs[0] == "back off" and "approach" in run.legs
    assert run.path[:, 1].min() < -0.2  # it backed away beyond the goal's depth


@pytest.mark.parametrize("offset", [0.0, 0.2, -0.1])
def test_other_camera_offsets_converge(offset: float) -> None:
    run = drive(_scenario((0.15, -0.1, 0.1), offset))
    assert np.all(np.abs(run.pose) < 0.01)


def test_the_ibvs_law_through_the_jacobian_stalls_where_this_one_converges() -> None:
    sc = _scenario(STARTS["right"])
    sc = dataclasses.replace(sc, control=dataclasses.replace(sc.control, law="ibvs"))
    with pytest.raises(AssertionError, match="not converged"):
        drive(sc)


def test_the_camera_pose_comes_back_from_the_homography() -> None:
    sc = load_scenario("paper-exp1")
    K = intrinsic_matrix(sc.camera)
    points = _plane_points(sc)
    desired = project(ground_to_camera(points, np.zeros(3)), K)
    g = np.random.default_rng(7)
    for _ in range(20):
        pose = np.array([g.uniform(-0.3, 0.3), g.uniform(-0.6, 0.3), g.uniform(-0.4, 0.4)])
        H, _ = cv2.findHomography(desired, project(ground_to_camera(points, pose), K))
        He = euclidean_homography(H, K)
        assert He is not None
        found = planar_pose(He, sc.target.distance_m)
        assert found is not None
        np.testing.assert_allclose(found, pose, atol=1e-6)
    tilted = np.eye(3)
    tilted[1, 1] = 1.5  # not a planar motion's
    assert planar_pose(tilted, 1.0) is None
    with pytest.raises(ValueError, match=r"\(3, 3\)"):
        planar_pose(np.eye(2), 1.0)


def test_the_planar_pose_feature_moves_as_its_interaction_matrix_says() -> None:
    pose = np.array([0.1, -0.2, 0.3])
    twist = np.array([0.05, -0.1, 0.2])
    dt = 1e-6
    rate = (integrate_planar(pose, twist, dt) - pose) / dt
    np.testing.assert_allclose(PlanarPose(pose).interaction() @ twist, rate, atol=1e-6)
    np.testing.assert_array_equal(PlanarPose(pose).error(), pose)
    with pytest.raises(ValueError, match=r"\(3,\)"):
        PlanarPose(np.zeros(2))


def test_polar_coordinates_of_the_camera_about_the_target() -> None:
    r, phi, psi = polar(np.array([0.0, 0.0, 0.0]), 1.0)
    assert (r, phi, psi) == (1.0, 0.0, 0.0)
    r, phi, psi = polar(np.array([0.0, 0.0, 0.0]), 1.0, 0.1)  # the wheel axis, 10 cm behind
    assert (r, phi, psi) == (pytest.approx(1.1), 0.0, 0.0)
    _, phi, psi = polar(np.array([0.0, 0.0, 0.3]), 1.0, 0.1)  # turned: the axis moves left
    assert phi < 0 and psi == pytest.approx(-0.3 - phi)
    r, phi, psi = polar(np.array([0.3, 0.0, 0.0]), 1.0)  # right of the axis: T to the left
    assert r == pytest.approx(math.hypot(0.3, 1.0)) and phi > 0 and psi == pytest.approx(-phi)
    _, _, psi = polar(np.array([0.0, 0.0, 0.2]), 1.0)  # turned right: T to the left
    assert psi == pytest.approx(-0.2)


def test_visible_fraction_of_the_target() -> None:
    sc = load_scenario("paper-exp1")
    corners = target_corners(sc.target)
    assert visible_fraction(ground_to_camera(corners, np.zeros(3)), sc.camera) == 1.0
    # 40 cm to the left, the 0.8 m target at 1 m shifts 240 px right: 320 of its 480 px show.
    shifted = ground_to_camera(corners, np.array([-0.4, 0.0, 0.0]))
    assert visible_fraction(shifted, sc.camera) == pytest.approx(2 / 3)
    assert visible_fraction(ground_to_camera(corners, np.array([0.0, 0.0, 1.5])), sc.camera) == 0
    with pytest.raises(ValueError, match="4 corners"):
        visible_fraction(corners[:3], sc.camera)


def test_the_law_follows_the_robot_unless_set() -> None:
    planar, uni = load_scenario("paper-exp1"), _scenario((0.0, 0.0, 0.0))
    assert planar.law == "ibvs" and uni.law == "unicycle"
    assert scenario_from_toml(to_toml(uni)).law == "unicycle"
    with pytest.raises(ConfigError, match="control.law: 'unicycle' steers a unicycle robot"):
        scenario_from_toml(to_toml(planar).replace('law = "auto"', 'law = "unicycle"'))
    ibvs = to_toml(uni).replace('law = "auto"', 'law = "ibvs"')
    assert scenario_from_toml(ibvs).law == "ibvs"
