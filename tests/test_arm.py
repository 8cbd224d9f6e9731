"""The simulated arm (shared.sim.arm): a camera twist moves the flange camera as commanded, the
joint limits hold along any command, and the inverse stays bounded at a singularity."""

from __future__ import annotations

from collections.abc import Iterator

import cv2
import numpy as np
import pybullet
import pytest

from vservo.shared.sim.arm import ARM_JOINTS, Arm, damped_least_squares
from vservo.shared.sim.urdf import arm_joints

# A camera 5 cm ahead of the flange along its z axis, its axes the flange's.
EMC = np.eye(4)
EMC[2, 3] = 0.05


@pytest.fixture
def arm() -> Iterator[Arm]:
    with Arm(EMC) as a:
        yield a


def _relative(bTc0: np.ndarray, bTc1: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The motion c0 → c1 in c0's frame: translation (3,) and rotation vector (3,)."""
    T = np.linalg.inv(bTc0) @ bTc1
    rvec, _ = cv2.Rodrigues(T[:3, :3])
    return T[:3, 3], rvec.ravel()


def test_a_camera_twist_moves_the_camera_so(arm: Arm) -> None:
    rng = np.random.default_rng(6)
    dt = 1e-3
    for _ in range(20):
        v = np.concatenate([rng.uniform(-0.05, 0.05, 3), rng.uniform(-0.2, 0.2, 3)])
        before = arm.camera_pose()
        cmd = arm.joint_velocities(v, dt)
        assert cmd.scale == 1.0 and not cmd.blocked
        arm.step(cmd.qdot, dt)
        t, r = _relative(before, arm.camera_pose())
        # First order in dt: the twist integrated over the step, to 1 % of its size.
        np.testing.assert_allclose(
            t, v[:3] * dt, atol=float(0.01 * np.linalg.norm(v[:3]) * dt + 1e-9)
        )
        np.testing.assert_allclose(
            r, v[3:] * dt, atol=float(0.01 * np.linalg.norm(v[3:]) * dt + 1e-9)
        )


def test_the_skeleton_runs_from_the_base_to_the_camera_on_rigid_links(arm: Arm) -> None:
    rng = np.random.default_rng(11)
    first = arm.skeleton()
    lengths = np.linalg.norm(np.diff(first, axis=0), axis=1)
    assert first.shape == (10, 3) and np.all(first[0] == 0) and lengths.sum() > 0.8
    for _ in range(10):
        arm.set_q(rng.uniform(arm.limits.lower, arm.limits.upper))
        points = arm.skeleton()
        np.testing.assert_allclose(points[-1], arm.camera_pose()[:3, 3], atol=1e-12)
        np.testing.assert_allclose(points[-2], arm.flange_pose()[:3, 3], atol=1e-12)
        # pybullet's link states are single precision: the links' lengths hold to 1e-6 m.
        np.testing.assert_allclose(
            np.linalg.norm(np.diff(points, axis=0), axis=1), lengths, atol=1e-6
        )


def test_the_joints_read_from_the_urdf_are_pybullets(arm: Arm) -> None:
    names, limits = arm_joints()
    info = [pybullet.getJointInfo(arm.body, j, physicsClientId=arm._client) for j in range(7)]
    assert (
        names == tuple(i[1].decode() for i in info) == tuple(f"panda_joint{k}" for k in range(1, 8))
    )
    np.testing.assert_array_equal(limits.lower, [i[8] for i in info])
    np.testing.assert_array_equal(limits.upper, [i[9] for i in info])
    np.testing.assert_array_equal(limits.velocity, [i[11] for i in info])


@pytest.mark.slow
def test_the_cli_does_not_print_pybullets_banner() -> None:
    """pybullet prints a line when imported: the command line's modules must not import it,
    or that line would open the output that programs read (``vservo status --json``, the
    URL of ``vservo view --web``). The arm's joints come from the URDF without it."""
    import subprocess
    import sys

    code = "import deploy.cli, deploy.export, deploy.runner, shared.sim.urdf"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True)
    assert out.stdout == "", out.stdout


def test_joint_limits_hold_along_any_command(arm: Arm) -> None:
    """Commands that drive the arm against its limits for a long time: every step stays
    inside the position limits and under the velocity limits."""
    rng = np.random.default_rng(11)
    dt = 0.05
    blocked = 0
    for k in range(1200):
        if k % 100 == 0:
            v = np.concatenate([rng.uniform(-0.3, 0.3, 3), rng.uniform(-1.0, 1.0, 3)])
        cmd = arm.joint_velocities(v, dt)
        assert np.all(np.abs(cmd.qdot) <= arm.limits.velocity * (1 + 1e-12))
        arm.step(cmd.qdot, dt)
        assert np.all(arm.q >= arm.limits.lower) and np.all(arm.q <= arm.limits.upper)
        blocked += bool(cmd.blocked)
    assert blocked > 0  # the commands did reach the limits


def test_bad_commands_are_refused_or_stop_the_arm(arm: Arm) -> None:
    with pytest.raises(ValueError, match=r"\(6,\)"):
        arm.joint_velocities(np.zeros(3), 0.1)
    cmd = arm.joint_velocities(np.array([np.nan, 0, 0, 0, 0, 0]), 0.1)
    assert cmd.scale == 0.0 and not cmd.qdot.any()
    with pytest.raises(ValueError, match="limits"):
        arm.set_q(arm.limits.upper + 0.1)
    with pytest.raises(ValueError, match=rf"\({ARM_JOINTS},\)"):
        arm.set_q(np.zeros(6))


def test_the_inverse_is_damped_at_a_singularity() -> None:
    """A Jacobian that lost a direction: the damped inverse stays bounded where the
    pseudo-inverse of a nearly singular one explodes."""
    rng = np.random.default_rng(4)
    J = rng.normal(size=(6, 7))
    U, s, Vt = np.linalg.svd(J, full_matrices=False)
    s[-1] = 1e-9
    J = (U * s) @ Vt
    xdot = U[:, -1]  # asks for motion along the lost direction
    qdot, w = damped_least_squares(J, xdot)
    assert w < 1e-6
    assert np.linalg.norm(qdot) < 1.0 / (2 * 0.05) + 1e-9  # ≤ 1/(2λ) for a unit ẋ
    assert np.linalg.norm(np.linalg.pinv(J) @ xdot) > 1e8


@pytest.mark.parametrize("name", ["arm-visp-tutorial", "arm-illumination", "arm-occlusion"])
@pytest.mark.slow
def test_the_arm_servoes_from_visps_tutorial_start_in_process(name: str) -> None:
    """The whole loop without the services: pybullet renders the flange camera, the
    scenario's perturbations apply as the camera service applies them, SURF and PROSAC match
    it against the goal image, the 6-DOF law commands the camera, the arm turns it into joint
    velocities. From ViSP's tutorial start it reaches the goal, in the dark and behind an
    occluder too."""
    from vservo.deploy.catalogue import load_scenario
    from vservo.shared.control.servo import ServoController
    from vservo.shared.geometry.frames import pose_vector
    from vservo.shared.sim.arm import camera_start
    from vservo.shared.sim.camera import perturb, sensor_noise
    from vservo.shared.sim.scene import Scene
    from vservo.shared.vision.pipeline import FeaturePipeline

    sc = load_scenario(name)
    with Scene(sc) as scene:
        arm = scene.arm
        assert arm is not None
        goal, _ = scene.render_arm(arm.q)
        wTcd = arm.camera_pose()
        arm.reach(camera_start(wTcd, sc.target.distance_m, sc.start.cMo))
        start_error = pose_vector(np.linalg.inv(wTcd) @ arm.camera_pose())
        assert (
            np.linalg.norm(start_error[:3]) > 0.3
            and np.degrees(np.linalg.norm(start_error[3:])) > 45
        )
        pipeline, servo = FeaturePipeline(sc.features, goal), ServoController(sc)
        for k in range(sc.run.max_iterations):
            image, _ = scene.render_arm(arm.q)
            image = perturb(
                image,
                sc.perturbations,
                sensor_noise(sc.perturbations, image.shape, np.random.default_rng([sc.seed, k])),
            )
            m = pipeline.process(image)
            out = servo.step(m.desired_xy, m.current_xy, m.inlier, m.H)
            assert out.status == "ok", out.reason
            if out.converged:
                break
            cmd = arm.joint_velocities(out.values, sc.run.dt_s)
            arm.step(cmd.qdot, sc.run.dt_s)
        assert out.converged and out.mean_px is not None and out.mean_px < sc.control.convergence_px
        error = pose_vector(np.linalg.inv(wTcd) @ arm.camera_pose())
        assert np.linalg.norm(error[:3]) < 0.003, error
        assert np.degrees(np.linalg.norm(error[3:])) < 0.3, error
