"""The pybullet world: a textured planar target, a robot body, and the robot's eye-in-hand
camera (DIRECT mode: no display; the same pose renders the same bytes).

World frame W (pybullet, z up): X_w = x_g, Y_w = z_g, Z_w = camera height − y_g, where g is the
ground frame of ``shared.geometry.kinematics``. The target stands ``distance_m`` ahead of the
desired camera, facing it, its centre on the desired optical axis.

Renderers (``camera.renderer``): ``warp`` draws the target alone by its exact homography
(``shared.sim.warp``: no pybullet, ~2 ms a frame), for a planar robot in an empty room, where
the target is all there is to see; ``egl`` is pybullet's OpenGL renderer through its EGL
plugin (Mesa's llvmpipe on a machine without a GPU); ``tiny`` is the TinyRenderer, slower,
whose cost grows with every pixel it shades (hence no floor; times in docs/benchmarks.md);
``auto`` takes ``warp`` where it draws the scene, else ``egl`` when the plugin loads and
``tiny`` otherwise. Each pybullet renderer puts pixel centres slightly differently;
``PIXEL_OFFSET`` holds what ``tests/test_scene.py`` measured.
"""

from __future__ import annotations

import contextlib
import ctypes
import importlib.util
import logging
import math
import os
import shutil
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import cv2
import numpy as np
import pybullet

from vservo.shared.config import Scenario
from vservo.shared.geometry.camera import intrinsic_matrix, target_corners
from vservo.shared.geometry.frames import (
    homogeneous,
    rotation_thetau,
    target_frame,
    thetau_quaternion,
)
from vservo.shared.geometry.kinematics import ground_to_camera
from vservo.shared.sim.arm import Arm, arm_at_goal
from vservo.shared.sim.camera import gl_projection, lens_view, simulated_lens
from vservo.shared.sim.room import build_room, poster_textures
from vservo.shared.sim.warp import PlanarWarp

NEAR_M, FAR_M = 0.05, 30.0
# Light (used by the TinyRenderer; the EGL renderer lights the scene its own way): a fixed
# direction, mostly ambient so that the target is evenly lit. Illumination changes are applied
# to the image (``shared.sim.camera.perturb``), the same way for both renderers.
LIGHT_DIRECTION = (0.4, -1.0, 1.2)
AMBIENT, DIFFUSE, SPECULAR = 0.7, 0.4, 0.0
# Where each renderer draws a point relative to the exact OpenGL pixel-centre convention
# (pixels, +u right, +v down): the projection matrix compensates for it.
PIXEL_OFFSET = {"tiny": (0.5, -0.5), "egl": (0.0, 0.0)}
_RENDERER_ID = {"tiny": pybullet.ER_TINY_RENDERER, "egl": pybullet.ER_BULLET_HARDWARE_OPENGL}

log = logging.getLogger("vservo.scene")


_LIBC = ctypes.CDLL(None)


@contextlib.contextmanager
def _quiet_stdout(*fds: int) -> Iterator[None]:
    """pybullet and its EGL plugin print build and GL details on the C stdout (and the device
    choice on stderr) when they start, first render and stop: keep them out of the logs.
    C stdio is flushed before the descriptors come back."""
    fds = fds or (1,)
    sys.stdout.flush()
    sys.stderr.flush()
    saved = [os.dup(fd) for fd in fds]
    try:
        with open(os.devnull, "wb") as devnull:
            for fd in fds:
                os.dup2(devnull.fileno(), fd)
        yield
    finally:
        _LIBC.fflush(None)
        for fd, copy in zip(fds, saved, strict=True):
            os.dup2(copy, fd)
            os.close(copy)


def _read_bgr(path: Path) -> np.ndarray:
    """A texture file as (H, W, 3) uint8 BGR (OpenCV's order)."""
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise RuntimeError(f"cannot read the texture {path}")
    return img


def _load_egl(client: int) -> str | None:
    """Load pybullet's EGL plugin into ``client``; None on success, else why not."""
    spec = importlib.util.find_spec("eglRenderer")
    if spec is None or spec.origin is None:
        return "pybullet's eglRenderer plugin is not installed"
    with _quiet_stdout(1, 2):
        plugin = pybullet.loadPlugin(spec.origin, "_eglRendererPlugin", physicsClientId=client)
    return None if plugin >= 0 else "the EGL plugin did not load (no libEGL or no Mesa driver?)"


# The desired camera of planar robots in the world: x_w, −z_w, y_w (OpenCV axes).
_PLANAR_CAMERA_AXES = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, -1.0, 0.0]])
# The quad's axes in the target frame o (x right, y down, z away from the camera): its x is
# o's x, its normal −y faces the camera (−z), its texture's up +z is −y.
_QUAD_IN_TARGET = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def _quaternion(R: np.ndarray) -> list[float]:
    """pybullet's (x, y, z, w) of a rotation (3, 3)."""
    return list(thetau_quaternion(rotation_thetau(R)))


_QUAD_OBJ = """# the target: a unit quad in the x–z plane, normal −y, texture v = 0 at the bottom
v -0.5 0 -0.5
v 0.5 0 -0.5
v 0.5 0 0.5
v -0.5 0 0.5
vt 0 0
vt 1 0
vt 1 1
vt 0 1
vn 0 -1 0
f 1/1/1 2/2/1 3/3/1
f 1/1/1 3/3/1 4/4/1
"""


class Scene:
    """One pybullet DIRECT client holding the scenario's world. Use as a context manager.
    ``renderer`` is the renderer in use: ``egl`` or ``tiny``. ``lens`` is the camera's lens
    (``shared.sim.camera.simulated_lens``); a distorted one is drawn by rendering a wider
    pinhole view and remapping it (``LensView``)."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self.lens = simulated_lens(scenario)
        self.view = lens_view(scenario.camera, self.lens)
        self._render = self.view.render if self.view is not None else scenario.camera
        self._client = -1
        self._tmp = Path(tempfile.mkdtemp(prefix="vservo-scene-"))
        self.arm: Arm | None = None
        self._warp: PlanarWarp | None = None
        if scenario.camera.renderer in ("auto", "warp") and scenario.target_alone:
            self.renderer = "warp"
            self._warp = PlanarWarp(
                cv2.cvtColor(_read_bgr(scenario.texture_path()), cv2.COLOR_BGR2RGB),
                intrinsic_matrix(self._render),
                self._render.width,
                self._render.height,
                NEAR_M,
                FAR_M,
            )
            return
        with _quiet_stdout():
            self._client = pybullet.connect(pybullet.DIRECT)
        if self._client < 0:
            raise RuntimeError("pybullet could not start a DIRECT client")
        try:
            self.renderer = self._choose_renderer(scenario.camera.renderer)
            offset = PIXEL_OFFSET[self.renderer]
            P = gl_projection(self._render, NEAR_M, FAR_M, pixel_offset=offset)
            self._projection = P.T.reshape(-1).tolist()  # pybullet takes column-major
            with _quiet_stdout():
                self._build()
        except BaseException:
            self.close()
            raise

    def _choose_renderer(self, wanted: str) -> str:
        if wanted == "tiny":
            return "tiny"
        why = _load_egl(self._client)
        if why is None:
            return "egl"
        if wanted == "egl":
            raise RuntimeError(f"camera.renderer = 'egl' is not available: {why}")
        log.warning("%s; rendering with the TinyRenderer instead", why)
        return "tiny"

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._client >= 0:
            with _quiet_stdout():
                pybullet.disconnect(self._client)
            self._client = -1
        shutil.rmtree(self._tmp, ignore_errors=True)

    def _build(self) -> None:
        sc, c = self.scenario, self._client
        t = sc.target
        # The target's frame o is the desired camera's moved distance_m along its optical
        # axis. Planar robots: the desired camera is at the height of the camera, looking
        # along the world's y (o's axes: x_w, −z_w, y_w; the quad's are the world's). The arm:
        # the camera on its flange at the goal joint positions.
        # Textures first: pybullet's OpenGL renderer gives a texture loaded after a URDF's
        # meshes one of the URDF's.
        texture = pybullet.loadTexture(str(self._texture_file()), physicsClientId=c)
        if texture < 0:
            raise RuntimeError(f"pybullet could not load the texture {sc.texture_path()}")
        posters = poster_textures(sc, c, self._tmp)
        if sc.robot.model == "arm":
            self.arm = arm_at_goal(sc.robot, client=c)
            self.goal_q = self.arm.q.copy()
            wTcd = self.arm.camera_pose()
        else:
            wTcd = homogeneous(_PLANAR_CAMERA_AXES, [0.0, 0.0, sc.camera.height_m])
        self.desired_camera = wTcd
        wTo = target_frame(wTcd, t.distance_m)
        quad_axes = wTo[:3, :3] @ _QUAD_IN_TARGET
        # Both renderers take the quad from a mesh file (the EGL one only from a file). It is
        # wound counter-clockwise as the camera sees it, else it would be culled.
        obj = self._tmp / "target.obj"
        obj.write_text(_QUAD_OBJ)
        quad = pybullet.createVisualShape(
            pybullet.GEOM_MESH,
            fileName=str(obj),
            meshScale=[t.width_m, 1.0, t.height_m],
            physicsClientId=c,
        )
        self.target_id = pybullet.createMultiBody(
            baseVisualShapeIndex=quad,
            basePosition=wTo[:3, 3].tolist(),
            baseOrientation=_quaternion(quad_axes),
            physicsClientId=c,
        )
        pybullet.changeVisualShape(
            self.target_id, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=c
        )
        if sc.world.room == "cluttered":
            build_room(sc, c, posters, obj, float(wTo[1, 3]))
        if self.arm is not None:
            return
        # The robot: a body behind the camera, placed kinematically (never simulated).
        body = pybullet.createVisualShape(
            pybullet.GEOM_BOX,
            halfExtents=[0.12, 0.15, 0.08],
            rgbaColor=[0.2, 0.3, 0.7, 1],
            physicsClientId=c,
        )
        self.robot_id = pybullet.createMultiBody(baseVisualShapeIndex=body, physicsClientId=c)

    def _texture_file(self) -> Path:
        """The target's texture as both renderers take it. pybullet's OpenGL renderer uploads
        RGB rows with OpenGL's default 4-byte unpack alignment: an image whose rows (3 bytes a
        pixel) are not a multiple of 4 bytes long comes out sheared, its last rows read past
        the end of the buffer (other bytes in every process: lockstep runs that differ). Such
        an image is resampled to the next width that is a multiple of 4; the texture covers
        the target whatever its size."""
        path = self.scenario.texture_path()
        img = _read_bgr(path)
        h, w = img.shape[:2]
        if w % 4 == 0:
            return path
        aligned = self._tmp / "texture.png"
        cv2.imwrite(str(aligned), cv2.resize(img, (w + 4 - w % 4, h), interpolation=cv2.INTER_AREA))
        return aligned

    def place_robot(self, pose: np.ndarray) -> None:
        """Put the robot body under the camera at ``pose`` (x_m, z_m, theta_rad)."""
        x, z, th = (float(v) for v in pose)
        back = 0.17 + self.scenario.robot.camera_offset_m
        pos = [x - back * math.sin(th), z - back * math.cos(th), 0.09]
        orn = pybullet.getQuaternionFromEuler([0, 0, -th])
        pybullet.resetBasePositionAndOrientation(
            self.robot_id, pos, orn, physicsClientId=self._client
        )

    def render(self, pose: np.ndarray) -> tuple[np.ndarray, float]:
        """The camera image at ``pose`` (x_m, z_m, theta_rad): (H, W, 3) uint8 RGB, rows top
        to bottom, and the time it took in ms."""
        started = time.perf_counter()
        if self._warp is not None:
            corners = ground_to_camera(target_corners(self.scenario.target), np.asarray(pose))
            rgb = self._warp.render(corners)
            if self.view is not None:
                rgb = self.view.apply(rgb)
            return rgb, (time.perf_counter() - started) * 1e3
        self.place_robot(pose)
        cam = self.scenario.camera
        x, z, th = (float(v) for v in pose)
        eye = [x, z, cam.height_m]
        ahead = [x + math.sin(th), z + math.cos(th), cam.height_m]
        return self._image(eye, ahead, [0, 0, 1], started)

    def render_goal(self) -> tuple[np.ndarray, np.ndarray, float]:
        """The desired view: its pose (zeros: (3,) planar, (6,) arm), the image and the time
        in ms."""
        if self.arm is None:
            return np.zeros(3), *self.render(np.zeros(3))
        return np.zeros(6), *self.render_arm(self.goal_q)

    def render_state(self, pose: np.ndarray, joints: np.ndarray | None) -> tuple[np.ndarray, float]:
        """The view of a simulator state: an arm's from its ``joints``, else from ``pose``."""
        return self.render(pose) if joints is None else self.render_arm(joints)

    def render_arm(self, q: np.ndarray) -> tuple[np.ndarray, float]:
        """The flange camera's image with the arm at joint positions ``q`` (7,) rad, as
        ``render``."""
        started = time.perf_counter()
        if self.arm is None:
            raise ValueError(f"this scene's robot is a {self.scenario.robot.model}, not an arm")
        self.arm.set_q(q)
        wTc = self.arm.camera_pose()
        eye = wTc[:3, 3]
        # OpenCV axes: the optical axis is z, the image's up is −y.
        return self._image(
            eye.tolist(), (eye + wTc[:3, 2]).tolist(), (-wTc[:3, 1]).tolist(), started
        )

    def _image(
        self, eye: list[float], ahead: list[float], up: list[float], started: float
    ) -> tuple[np.ndarray, float]:
        cam = self._render
        view = pybullet.computeViewMatrix(eye, ahead, up, physicsClientId=self._client)
        # Every light parameter is passed every time: pybullet keeps them between calls.
        with _quiet_stdout():
            _, _, rgba, _, _ = pybullet.getCameraImage(
                cam.width,
                cam.height,
                viewMatrix=view,
                projectionMatrix=self._projection,
                renderer=_RENDERER_ID[self.renderer],
                lightDirection=LIGHT_DIRECTION,
                lightColor=[1, 1, 1],
                lightDistance=10.0,
                shadow=0,
                lightAmbientCoeff=AMBIENT,
                lightDiffuseCoeff=DIFFUSE,
                lightSpecularCoeff=SPECULAR,
                flags=pybullet.ER_NO_SEGMENTATION_MASK,
                physicsClientId=self._client,
            )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)[:, :, :3]
        if self.view is not None:
            rgb = self.view.apply(rgb)
        return np.ascontiguousarray(rgb), (time.perf_counter() - started) * 1e3

    def target_corners_ground(self) -> np.ndarray:
        """The target's corners (4, 3) in the ground frame (``camera.target_corners``)."""
        return target_corners(self.scenario.target)
