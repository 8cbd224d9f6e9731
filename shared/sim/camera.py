"""What the simulated camera adds to the pinhole model (``shared.geometry.camera``): the
renderer's projection matrix and the image perturbations.

Pixel coordinates: u right, v down, origin at the centre of the top-left pixel (OpenCV).
"""

from __future__ import annotations

from concurrent.futures import Future, ThreadPoolExecutor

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


def sensor_noise(
    pert: PerturbationConfig, shape: tuple[int, ...], rng: np.random.Generator
) -> np.ndarray | None:
    """The sensor noise of one frame: σ·N(0, 1) per pixel and channel, float64 of ``shape``
    (H, W, 3), drawn from ``rng`` (seed it per frame); None for a scenario without noise."""
    return rng.normal(0.0, pert.noise_sigma, shape) if pert.noise_sigma > 0 else None


def perturb(rgb: np.ndarray, pert: PerturbationConfig, noise: np.ndarray | None) -> np.ndarray:
    """The scenario's perturbations applied to a rendered (H, W, 3) uint8 image, in the order a
    camera would see them: illumination (every pixel scaled, saturating at 255, like a change of
    light or exposure), blur, occluding patches, then the sensor noise ``noise``
    (``sensor_noise``, used up: it is added in place)."""
    img = rgb
    if pert.illumination != 1.0:  # per grey level: a table of 256 (as float32 arithmetic)
        levels = np.arange(256, dtype=np.float32) * pert.illumination
        img = cv2.LUT(img, np.clip(np.rint(levels), 0, 255).astype(np.uint8))
    if pert.blur_sigma_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), pert.blur_sigma_px)
    if pert.occlusions:
        img = img.copy()
        h, w = img.shape[:2]
        for u0, v0, u1, v1 in pert.occlusions:
            img[round(v0 * h) : round(v1 * h), round(u0 * w) : round(u1 * w)] = 128
    if noise is not None:  # in place: a frame's temporaries are 7 MB each
        if noise.shape != img.shape:
            raise ValueError(f"noise of shape {noise.shape} for an image of {img.shape}")
        noise += img
        img = np.clip(np.rint(noise, out=noise), 0, 255, out=noise).astype(np.uint8)
    return np.ascontiguousarray(img)


class FrameNoise:
    """Each frame's sensor noise, from ``numpy.random.default_rng([seed, seq])`` (a frame's
    image does not depend on the frames rendered before it), the next frame's (seq + 1: a
    lockstep run's next) drawn ahead on a thread while the camera waits for its state:
    900 000 normals are a sixth of a frame's work, off the loop's path. What ``take`` returns
    is what ``sensor_noise`` would, whichever frame comes. Use as a context manager."""

    def __init__(self, seed: int, pert: PerturbationConfig, shape: tuple[int, ...]) -> None:
        self._seed, self._pert, self._shape = seed, pert, shape
        self._pool = ThreadPoolExecutor(max_workers=1, thread_name_prefix="noise")
        self._ahead: tuple[int, Future[np.ndarray | None]] | None = None

    def _draw(self, seq: int) -> np.ndarray | None:
        return sensor_noise(self._pert, self._shape, np.random.default_rng([self._seed, seq]))

    def take(self, seq: int) -> np.ndarray | None:
        """Frame ``seq``'s noise (None without noise); the draw of frame seq + 1 begins."""
        if self._pert.noise_sigma <= 0:
            return None
        ahead, self._ahead = self._ahead, None
        if ahead is not None and ahead[0] == seq:
            noise = ahead[1].result()
        else:
            if ahead is not None:
                ahead[1].cancel()
            noise = self._draw(seq)
        self._ahead = (seq + 1, self._pool.submit(self._draw, seq + 1))
        return noise

    def __enter__(self) -> FrameNoise:
        return self

    def __exit__(self, *exc: object) -> None:
        self._pool.shutdown(wait=True, cancel_futures=True)
