"""The pybullet world: a textured planar target, a robot body, and the robot's
eye-in-hand camera rendered with the TinyRenderer (DIRECT mode, no display, deterministic).

World frame W (pybullet, z up): X_w = x_g, Y_w = z_g, Z_w = camera height − y_g, where g is the
ground frame of ``shared.sim.kinematics``. The target stands ``distance_m`` ahead of the
desired camera, facing it, its centre on the desired optical axis. There is no floor: the
TinyRenderer's cost grows with the pixels it shades, and a floor visible below the target
added about 11 ms to each 640×480 frame for no visual feature the servo uses.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pybullet

from shared.config import Scenario
from shared.sim.camera import gl_projection

NEAR_M, FAR_M = 0.05, 30.0
# Light: a fixed direction, mostly ambient so that the target is evenly lit; illumination
# scales all three coefficients, which darkens or brightens the image uniformly.
LIGHT_DIRECTION = (0.4, -1.0, 1.2)
AMBIENT, DIFFUSE, SPECULAR = 0.7, 0.4, 0.0


class Scene:
    """One pybullet DIRECT client holding the scenario's world. Use as a context manager."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._client = pybullet.connect(pybullet.DIRECT)
        if self._client < 0:
            raise RuntimeError("pybullet could not start a DIRECT client")
        self._projection = gl_projection(scenario.camera, NEAR_M, FAR_M).T.reshape(-1).tolist()
        self._build()

    def __enter__(self) -> Scene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def close(self) -> None:
        if self._client >= 0:
            pybullet.disconnect(self._client)
            self._client = -1

    def _build(self) -> None:
        sc, c = self.scenario, self._client
        h = sc.camera.height_m
        t = sc.target
        # Target quad in W, wound counter-clockwise as the camera sees it (else it is culled);
        # texture v = 0 is the image's bottom row.
        hw, hh, d = t.width_m / 2, t.height_m / 2, t.distance_m
        vertices = [[-hw, d, h - hh], [hw, d, h - hh], [hw, d, h + hh], [-hw, d, h + hh]]
        uvs = [[0, 0], [1, 0], [1, 1], [0, 1]]
        normals = [[0, -1, 0]] * 4
        quad = pybullet.createVisualShape(
            pybullet.GEOM_MESH,
            vertices=vertices,
            indices=[0, 1, 2, 0, 2, 3],
            uvs=uvs,
            normals=normals,
            physicsClientId=c,
        )
        self.target_id = pybullet.createMultiBody(baseVisualShapeIndex=quad, physicsClientId=c)
        texture = pybullet.loadTexture(str(sc.texture_path()), physicsClientId=c)
        if texture < 0:
            raise RuntimeError(f"pybullet could not load the texture {sc.texture_path()}")
        pybullet.changeVisualShape(
            self.target_id,
            -1,
            textureUniqueId=texture,
            rgbaColor=[1, 1, 1, 1],
            physicsClientId=c,
        )
        # The robot: a body behind the camera, placed kinematically (never simulated).
        body = pybullet.createVisualShape(
            pybullet.GEOM_BOX,
            halfExtents=[0.12, 0.15, 0.08],
            rgbaColor=[0.2, 0.3, 0.7, 1],
            physicsClientId=c,
        )
        self.robot_id = pybullet.createMultiBody(baseVisualShapeIndex=body, physicsClientId=c)

    def place_robot(self, pose: np.ndarray) -> None:
        """Put the robot body under the camera at ``pose`` (x_m, z_m, theta_rad)."""
        x, z, th = (float(v) for v in pose)
        back = 0.17 + self.scenario.robot.camera_offset_m
        pos = [x - back * math.sin(th), z - back * math.cos(th), 0.09]
        orn = pybullet.getQuaternionFromEuler([0, 0, -th])
        pybullet.resetBasePositionAndOrientation(
            self.robot_id, pos, orn, physicsClientId=self._client
        )

    def render(self, pose: np.ndarray, illumination: float = 1.0) -> tuple[np.ndarray, float]:
        """The camera image at ``pose`` (x_m, z_m, theta_rad): (H, W, 3) uint8 RGB, rows top
        to bottom, and the time it took in ms. The same pose renders the same bytes."""
        started = time.perf_counter()
        self.place_robot(pose)
        cam = self.scenario.camera
        x, z, th = (float(v) for v in pose)
        eye = [x, z, cam.height_m]
        ahead = [x + math.sin(th), z + math.cos(th), cam.height_m]
        view = pybullet.computeViewMatrix(eye, ahead, [0, 0, 1], physicsClientId=self._client)
        # Every light parameter is passed every time: pybullet keeps them between calls.
        _, _, rgba, _, _ = pybullet.getCameraImage(
            cam.width,
            cam.height,
            viewMatrix=view,
            projectionMatrix=self._projection,
            renderer=pybullet.ER_TINY_RENDERER,
            lightDirection=LIGHT_DIRECTION,
            lightColor=[1, 1, 1],
            lightDistance=10.0,
            shadow=0,
            lightAmbientCoeff=AMBIENT * illumination,
            lightDiffuseCoeff=DIFFUSE * illumination,
            lightSpecularCoeff=SPECULAR * illumination,
            flags=pybullet.ER_NO_SEGMENTATION_MASK,
            physicsClientId=self._client,
        )
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(cam.height, cam.width, 4)[:, :, :3]
        return np.ascontiguousarray(rgb), (time.perf_counter() - started) * 1e3

    def target_corners_ground(self) -> np.ndarray:
        """The target's corners (4, 3) in the ground frame: top-left, top-right, bottom-right,
        bottom-left as the desired camera sees them."""
        t = self.scenario.target
        hw, hh = t.width_m / 2, t.height_m / 2
        return np.array(
            [
                [-hw, -hh, t.distance_m],
                [hw, -hh, t.distance_m],
                [hw, hh, t.distance_m],
                [-hw, hh, t.distance_m],
            ]
        )
