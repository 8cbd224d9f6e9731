"""What the simulated camera adds to the pinhole model (``shared.geometry.camera``): the
renderer's projection matrix and the image perturbations.

Pixel coordinates: u right, v down, origin at the centre of the top-left pixel (OpenCV).
"""

from __future__ import annotations

import cv2
import numpy as np

from shared.config import CameraConfig, PerturbationConfig


def gl_projection(
    cam: CameraConfig, near: float, far: float, pixel_offset: tuple[float, float] = (0.0, 0.0)
) -> np.ndarray:
    """OpenGL projection matrix (4, 4, row-major) equivalent to K for a width×height image.

    The GL camera looks down −z with y up; pixel u's centre is at NDC 2(u + 0.5)/W − 1 and row
    v's at 1 − 2(v + 0.5)/H. ``pixel_offset`` (du, dv) is where a renderer draws a point
    relative to that convention, in pixels; the matrix shifts the principal point to cancel it
    (see ``shared.sim.scene.PIXEL_OFFSET``).
    """
    w, h = cam.width, cam.height
    cx, cy = cam.cx - pixel_offset[0], cam.cy - pixel_offset[1]
    return np.array(
        [
            [2 * cam.fx / w, 0.0, 1 - (2 * cx + 1) / w, 0.0],
            [0.0, 2 * cam.fy / h, (2 * cy + 1) / h - 1, 0.0],
            [0.0, 0.0, -(far + near) / (far - near), -2 * far * near / (far - near)],
            [0.0, 0.0, -1.0, 0.0],
        ]
    )


def perturb(rgb: np.ndarray, pert: PerturbationConfig, rng: np.random.Generator) -> np.ndarray:
    """The scenario's perturbations applied to a rendered (H, W, 3) uint8 image, in the order a
    camera would see them: illumination (every pixel scaled, saturating at 255, like a change of
    light or exposure), blur, occluding patches, then sensor noise drawn from ``rng`` (seed it
    per frame)."""
    img = rgb
    if pert.illumination != 1.0:
        img = np.clip(np.rint(img.astype(np.float32) * pert.illumination), 0, 255).astype(np.uint8)
    if pert.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), pert.blur_sigma_px)
    if pert.occlusions:
        img = img.copy()
        h, w = img.shape[:2]
        for u0, v0, u1, v1 in pert.occlusions:
            img[round(v0 * h) : round(v1 * h), round(u0 * w) : round(u1 * w)] = 128
    if pert.noise_sigma > 0:
        noisy = img.astype(np.float32) + rng.normal(0.0, pert.noise_sigma, img.shape)
        img = np.clip(np.rint(noisy), 0, 255).astype(np.uint8)
    return np.ascontiguousarray(img)
