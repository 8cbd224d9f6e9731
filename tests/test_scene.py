"""The pybullet scene renders what the pinhole model predicts, deterministically."""

from __future__ import annotations

import dataclasses
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.conftest import REPO
from vservo.deploy.catalogue import load_scenario
from vservo.shared.config import PerturbationConfig, Scenario, to_toml
from vservo.shared.geometry.camera import intrinsic_matrix, project
from vservo.shared.geometry.kinematics import ground_to_camera
from vservo.shared.sim.camera import FrameNoise, perturb, sensor_noise
from vservo.shared.sim.scene import Scene, _load_egl
from vservo.shared.sim.warp import BACKGROUND_RGB, SHADE


def _egl_missing() -> str | None:
    import pybullet

    client = pybullet.connect(pybullet.DIRECT)
    try:
        return _load_egl(client)
    finally:
        pybullet.disconnect(client)


EGL_MISSING = _egl_missing()
RENDERERS = [
    "warp",
    "tiny",
    pytest.param("egl", marks=pytest.mark.skipif(bool(EGL_MISSING), reason=str(EGL_MISSING))),
]
needs_egl = pytest.mark.skipif(bool(EGL_MISSING), reason=str(EGL_MISSING))


def _with_renderer(sc: Scenario, renderer: str) -> Scenario:
    return sc.with_overrides(camera={"renderer": renderer})


@pytest.fixture(params=RENDERERS)
def renderer(request: pytest.FixtureRequest) -> str:
    return str(request.param)


@pytest.fixture
def dark_target(tmp_path: Path, renderer: str) -> Scenario:
    """A small, uniformly dark target on a light background: easy to segment."""
    texture = tmp_path / "dark.png"
    cv2.imwrite(str(texture), np.full((64, 64, 3), 30, np.uint8))
    sc = _with_renderer(load_scenario("paper-exp1"), renderer)
    return dataclasses.replace(
        sc, target=dataclasses.replace(sc.target, texture=str(texture), width_m=0.6, height_m=0.45)
    )


def _polygon_centroid_area(p: np.ndarray) -> tuple[np.ndarray, float]:
    x, y = p[:, 0], p[:, 1]
    xn, yn = np.roll(x, -1), np.roll(y, -1)
    cross = x * yn - xn * y
    area = cross.sum() / 2
    cx = ((x + xn) * cross).sum() / (6 * area)
    cy = ((y + yn) * cross).sum() / (6 * area)
    return np.array([cx, cy]), abs(area)


@pytest.mark.parametrize(
    "pose", [[0.0, 0.0, 0.0], [0.05, 0.1, -0.05], [0.08, -0.2, 0.15], [-0.1, -0.3, -0.08]]
)
def test_render_matches_the_pinhole_projection(dark_target, pose: list[float]) -> None:
    pose_a = np.array(pose)
    with Scene(dark_target) as scene:
        assert scene.renderer == dark_target.camera.renderer
        rgb, _ = scene.render(pose_a)
        corners = project(
            ground_to_camera(scene.target_corners_ground(), pose_a),
            intrinsic_matrix(dark_target.camera),
        )
    mask = np.all(rgb < 128, axis=2)
    vs, us = np.nonzero(mask)
    centroid = np.array([us.mean(), vs.mean()])
    want, area = _polygon_centroid_area(corners)
    # A principal point off by one pixel would show as a 1 px shift of the centroid.
    np.testing.assert_allclose(centroid, want, atol=0.25)
    assert mask.sum() == pytest.approx(area, rel=0.01)


def test_same_pose_renders_the_same_bytes(renderer: str) -> None:
    sc = _with_renderer(load_scenario("paper-exp1"), renderer)
    with Scene(sc) as scene:
        a, _ = scene.render(np.array([0.1, 0.1, 0.1]))
        b, _ = scene.render(np.array([0.05, 0.0, 0.0]))
        c, _ = scene.render(np.array([0.1, 0.1, 0.1]))
    assert np.array_equal(a, c) and not np.array_equal(a, b)
    assert a.shape == (480, 640, 3) and a.dtype == np.uint8


@pytest.mark.slow
def test_a_texture_of_any_width_is_drawn_straight_and_the_same_in_every_process(
    tmp_path: Path, renderer: str
) -> None:
    # 451 px: rows of 1353 bytes, not a multiple of OpenGL's 4-byte unpack alignment.
    img = np.zeros((300, 451, 3), np.uint8)
    img[:, 225:] = 255
    texture = tmp_path / "odd.png"
    cv2.imwrite(str(texture), img)
    sc = _with_renderer(load_scenario("paper-exp1"), renderer)
    sc = dataclasses.replace(sc, target=dataclasses.replace(sc.target, texture=str(texture)))
    scenario = tmp_path / "odd.toml"
    scenario.write_text(to_toml(sc))
    code = (
        "import hashlib, sys, numpy as np\n"
        "from vservo.shared.config import load_scenario\n"
        "from vservo.shared.sim.scene import Scene\n"
        "with Scene(load_scenario(sys.argv[1])) as s:\n"
        "    print(hashlib.sha256(s.render(np.zeros(3))[0].tobytes()).hexdigest())\n"
    )
    digests = {
        subprocess.run(
            [sys.executable, "-c", code, str(scenario)],
            cwd=REPO,
            check=True,
            capture_output=True,
            text=True,
        ).stdout.split()[-1]
        for _ in range(2)
    }
    assert len(digests) == 1
    with Scene(sc) as scene:
        rgb, _ = scene.render(np.zeros(3))
    grey = rgb.mean(axis=2)
    # The target spans u = 80…560; its black half ends at the middle, on every row: straight.
    edges = [80 + int(np.argmax(row[80:560] > 128)) for row in grey[20:460:20]]
    assert max(edges) - min(edges) <= 1 and abs(np.mean(edges) - 320) <= 2, edges


def test_illumination_scales_and_saturates() -> None:
    img = np.array([[[10, 100, 200]]], np.uint8).repeat(16, 0).repeat(16, 1)
    dim = perturb(img, PerturbationConfig(illumination=0.6), None)
    bright = perturb(img, PerturbationConfig(illumination=1.5), None)
    assert dim[0, 0].tolist() == [6, 60, 120]
    assert bright[0, 0].tolist() == [15, 150, 255]
    assert np.array_equal(perturb(img, PerturbationConfig(), None), img)


def test_perturbations_are_seeded() -> None:
    img = np.full((48, 64, 3), 100, np.uint8)
    pert = PerturbationConfig(
        noise_sigma=5.0, blur_sigma_px=1.0, occlusions=((0.0, 0.0, 0.5, 0.5),)
    )
    a, b, c = (
        perturb(img, pert, sensor_noise(pert, img.shape, np.random.default_rng([1, k])))
        for k in (7, 7, 8)
    )
    assert np.array_equal(a, b) and not np.array_equal(a, c)
    assert abs(a[:24, :32].mean() - 128) < 3  # the occluded quarter is grey
    assert 4.0 < a[30:, 40:].astype(float).std() < 6.0


def test_sensor_noise_is_gaussian_and_each_value_rounds_to_the_nearest_grey_level() -> None:
    from scipy import stats

    pert = PerturbationConfig(noise_sigma=4.0)
    shape = (480, 640, 3)
    noise = sensor_noise(pert, shape, np.random.default_rng([3, 0]))
    assert noise is not None and noise.shape == shape and noise.dtype == np.int16
    grey = noise / 16.0
    assert abs(grey.mean()) < 0.02 and grey.std() == pytest.approx(4.0, rel=0.005)
    assert abs(stats.kurtosis(grey, axis=None)) < 0.02 and abs(stats.skew(grey, axis=None)) < 0.01
    ks = stats.kstest(grey.ravel()[::7], stats.norm(scale=4.0).cdf)
    # the steps of the 1/16 grey level the values are quantised to are 0.006 high at the mode;
    # a σ 10 % off would give 0.04
    assert ks.statistic < 0.01
    img = np.random.default_rng(4).integers(0, 256, shape, dtype=np.uint8)
    want = np.clip(np.floor(img + grey + 0.5), 0, 255).astype(np.uint8)
    np.testing.assert_array_equal(perturb(img, pert, noise), want)


def test_auto_takes_the_warp_where_it_draws_the_scene_else_egl_where_it_loads() -> None:
    sc = load_scenario("paper-exp1")
    assert sc.camera.renderer == "auto"
    with Scene(sc) as scene:
        assert scene.renderer == "warp"  # a planar robot in an empty room
    room = sc.with_overrides(world={"room": "cluttered"})
    with Scene(room) as scene:
        assert scene.renderer == ("tiny" if EGL_MISSING else "egl")


def test_the_warp_draws_only_the_target_alone() -> None:
    from vservo.shared.config import ConfigError

    sc = load_scenario("paper-exp1")
    with pytest.raises(ConfigError, match="camera.renderer: 'warp' draws the target alone"):
        sc.with_overrides(camera={"renderer": "warp"}, world={"room": "cluttered"})
    with pytest.raises(ConfigError, match="camera.renderer: 'warp'"):
        load_scenario("arm-visp-tutorial").with_overrides(camera={"renderer": "warp"})


# Poses (x_m, z_m, theta_rad) from the goal outwards, then the hard cases of a renderer: the
# camera at the target with part of it behind the near plane, turned away, and behind it.
WARP_POSES = [
    [0.0, 0.0, 0.0],
    [0.11, 0.13, 0.12],
    [0.3, -0.8, 0.3],
    [-0.2, -1.5, -0.2],
    [0.4, -2.5, 0.1],
    [0.0, 0.9, 0.0],
    [0.2, 0.9, -1.3],
    [0.0, 0.96, 1.2],
    [0.5, 0.7, 1.2],
    [0.0, 1.3, math.pi],
]


@needs_egl
def test_the_warp_draws_what_pybullets_opengl_renderer_draws() -> None:
    """The same background, shade, outline and texture: on every pose within a grey level
    on average, and 99 % of the pixels within a tenth of the range (the rest are the
    target's edges and its finest texture, filtered otherwise)."""
    sc = load_scenario("paper-exp1")
    with Scene(sc) as warp, Scene(_with_renderer(sc, "egl")) as egl:
        assert warp.renderer == "warp"
        for pose in WARP_POSES:
            a, _ = warp.render(np.array(pose))
            b, _ = egl.render(np.array(pose))
            d = np.abs(a.astype(np.int16) - b.astype(np.int16))
            assert d.mean() < 1.0 and np.percentile(d, 99) <= 12, (pose, d.mean())
        # The shade: pybullet's light on the texture at the goal, where a texel is a pixel.
        goal, _ = egl.render(np.zeros(3))
        bgr = cv2.imread(str(sc.texture_path()))
        assert bgr is not None
        texture = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
        # The target spans u 80…560, v 0…480 (0.8 m at 1 m, f 600 px): its inner part.
        drawn = cv2.resize(texture, (480, 480), interpolation=cv2.INTER_AREA)[60:420, 60:420]
        x = drawn.astype(float).ravel()
        y = goal[60:420, 140:500].astype(float).ravel()
        assert float(x @ y / (x @ x)) == pytest.approx(SHADE, abs=0.003)
        assert tuple(goal[0, 0]) == BACKGROUND_RGB  # a corner pixel: the clear colour


def test_the_warp_clips_at_the_near_plane_and_culls_the_back() -> None:
    """The camera at the target: the part of it behind the near plane is not drawn, nor
    anything mirrored behind the camera; from behind, the one-sided target is not drawn."""
    sc = load_scenario("paper-exp1").with_overrides(target={"texture": "astronaut.png"})
    with Scene(sc) as scene:
        behind, _ = scene.render(np.array([0.0, 1.3, math.pi]))  # looking back at its back
        assert np.all(behind == BACKGROUND_RGB)
        away, _ = scene.render(np.array([0.0, 0.5, math.pi]))  # in front, looking away
        assert np.all(away == BACKGROUND_RGB)
        near, _ = scene.render(np.array([0.2, 0.9, -1.3]))  # 0.1 m off the plane, turned
        target = np.any(near != BACKGROUND_RGB, axis=2)
        # the target's edge is a vertical line: columns left of it see the room's grey only
        cols = np.nonzero(target.any(axis=0))[0]
        assert 0 < cols.min() and target[:, cols.min() + 2 :].mean() > 0.95
        assert not target[:, : cols.min()].any()


def test_frame_noise_drawn_ahead_is_each_frames_own() -> None:
    """``FrameNoise`` draws frame seq + 1 while frame seq is processed; whatever frame is asked
    for — the next, one further, one again — it is that frame's own draw."""
    pert = PerturbationConfig(noise_sigma=3.0)
    shape = (48, 64, 3)
    with FrameNoise(5, pert, shape) as noise:
        for seq in (0, 1, 2, 7, 8, 8, 3):
            want = sensor_noise(pert, shape, np.random.default_rng([5, seq]))
            got = noise.take(seq)
            assert got is not None and want is not None and np.array_equal(got, want), seq
    with FrameNoise(5, PerturbationConfig(), shape) as quiet:
        assert quiet.take(0) is None
    with pytest.raises(ValueError, match="noise of shape"):
        perturb(np.zeros((4, 4, 3), np.uint8), pert, np.zeros((4, 5, 3)))


def test_the_cluttered_room_surrounds_the_target_and_renders_the_same_bytes() -> None:
    """``[world] room = "cluttered"``: walls, furniture and seeded posters appear around the
    target (the target itself is unchanged), two scenes render the same bytes, and another
    seed hangs other posters."""
    from vservo.deploy.catalogue import load_scenario

    base = load_scenario("paper-exp1").with_overrides(camera={"renderer": "tiny"})
    room = base.with_overrides(world={"room": "cluttered"})
    pose = np.array([0.11, -0.4, 0.25])  # back and turned: the room is in view
    with Scene(base) as empty:
        plain, _ = empty.render(pose)
    with Scene(room) as a, Scene(room) as b:
        ra, _ = a.render(pose)
        rb, _ = b.render(pose)
    np.testing.assert_array_equal(ra, rb)
    changed = np.any(ra != plain, axis=2)
    assert 0.2 < changed.mean() < 0.9, changed.mean()  # the room, not the target, changed
    with Scene(dataclasses.replace(room, seed=room.seed + 1)) as c:
        rc, _ = c.render(pose)
    assert np.any(rc != ra)


def test_the_room_is_validated_at_load() -> None:
    from vservo.deploy.catalogue import load_scenario
    from vservo.shared.config import ConfigError

    sc = load_scenario("paper-exp1")
    with pytest.raises(ConfigError, match="posters"):
        sc.with_overrides(world={"room": "cluttered", "posters": 40})
    with pytest.raises(ConfigError, match="room"):
        sc.with_overrides(world={"room": "garden"})
    with pytest.raises(ConfigError, match="world.room"):
        load_scenario("arm-visp-tutorial").with_overrides(world={"room": "cluttered"})
