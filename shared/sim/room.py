"""A cluttered room around the target (``[world] room = "cluttered"``): a floor, a back wall
and two side walls, furniture from pybullet_data, and distractor posters — other textured
planes whose features compete with the target's, so that the estimator has a second plane
and a background to reject.

World frame W as in ``shared.sim.scene`` (z up; the target faces the desired camera along
+y). Everything is seeded by the scenario's seed and placed outside the corridor between
the start poses and the target, so that it never hides the target.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pybullet
import pybullet_data

from vservo.shared.config import Scenario

WALL_COLOUR = [0.82, 0.80, 0.74, 1.0]
FURNITURE = (  # (URDF in pybullet_data, scaling, x_w, y_w) beside and behind the target
    ("table/table.urdf", 1.0, -1.2, 1.7),
    ("table_square/table_square.urdf", 1.0, 1.25, 1.9),
    ("duck_vhacd.urdf", 2.5, 0.75, 1.25),
    ("teddy_vhacd.urdf", 4.0, -0.8, 1.2),
)


def poster_texture(rng: np.random.Generator, size: int = 256) -> np.ndarray:
    """A distractor poster (size, size, 3) uint8 RGB: seeded rectangles, discs and lines on a
    light background — corners and blobs for a detector, nothing of the target's."""
    img = np.full((size, size, 3), rng.integers(170, 250, 3), np.uint8)
    for _ in range(40):
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        x0, y0 = (int(v) for v in rng.integers(0, size, 2))
        kind = rng.integers(3)
        if kind == 0:
            x1, y1 = (int(v) for v in rng.integers(0, size, 2))
            cv2.rectangle(img, (x0, y0), (x1, y1), colour, -1)
        elif kind == 1:
            cv2.circle(img, (x0, y0), int(rng.integers(4, size // 6)), colour, -1)
        else:
            x1, y1 = (int(v) for v in rng.integers(0, size, 2))
            cv2.line(img, (x0, y0), (x1, y1), colour, int(rng.integers(2, 8)))
    return img


def poster_textures(sc: Scenario, client: int, tmp: Path) -> list[int]:
    """Make and load the posters' textures. Call before any URDF is loaded: pybullet's
    OpenGL renderer gives a texture loaded after a URDF's meshes one of theirs."""
    rng = np.random.default_rng([sc.seed, 7])
    ids = []
    for k in range(sc.world.posters if sc.world.room == "cluttered" else 0):
        path = tmp / f"poster{k}.png"
        cv2.imwrite(str(path), cv2.cvtColor(poster_texture(rng), cv2.COLOR_RGB2BGR))
        ids.append(pybullet.loadTexture(str(path), physicsClientId=client))
    return ids


def build_room(
    sc: Scenario, client: int, textures: list[int], quad_obj: Path, target_y: float
) -> None:
    """Add the room to the pybullet ``client``; ``textures``: ``poster_textures``';
    ``quad_obj``: the unit quad mesh (normal −y) the target uses; ``target_y``: the target's
    distance along y_w."""
    rng = np.random.default_rng([sc.seed, 8])
    pybullet.setAdditionalSearchPath(pybullet_data.getDataPath(), physicsClientId=client)
    pybullet.loadURDF("plane.urdf", [0, 0, 0], useFixedBase=True, physicsClientId=client)
    back = target_y + 1.5
    for half, pos in (
        ([3.0, 0.05, 1.5], [0.0, back, 1.5]),
        ([0.05, 3.0, 1.5], [-2.5, back - 3.0, 1.5]),
        ([0.05, 3.0, 1.5], [2.5, back - 3.0, 1.5]),
    ):
        shape = pybullet.createVisualShape(
            pybullet.GEOM_BOX, halfExtents=half, rgbaColor=WALL_COLOUR, physicsClientId=client
        )
        pybullet.createMultiBody(
            baseVisualShapeIndex=shape, basePosition=pos, physicsClientId=client
        )
    if sc.world.furniture:
        for urdf, scale, x, y in FURNITURE:
            pybullet.loadURDF(
                urdf,
                [x, target_y + (y - 1.0), 0.0],
                useFixedBase=True,
                globalScaling=scale,
                physicsClientId=client,
            )
    for k, texture in enumerate(textures):
        side = float(rng.uniform(0.5, 0.9))
        # A mesh file of its own: pybullet shares one file's visual shape, texture and all.
        mesh = quad_obj.with_name(f"poster{k}.obj")
        mesh.write_text(quad_obj.read_text())
        quad = pybullet.createVisualShape(
            pybullet.GEOM_MESH,
            fileName=str(mesh),
            meshScale=[side, 1.0, side],
            physicsClientId=client,
        )
        x = float(rng.choice([-1.0, 1.0]) * rng.uniform(0.7, 1.8))
        z = float(rng.uniform(0.4, 1.4))
        body = pybullet.createMultiBody(
            baseVisualShapeIndex=quad, basePosition=[x, back - 0.06, z], physicsClientId=client
        )
        pybullet.changeVisualShape(
            body, -1, textureUniqueId=texture, rgbaColor=[1, 1, 1, 1], physicsClientId=client
        )
