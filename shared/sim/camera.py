"""What the simulated camera adds to the pinhole model (``shared.geometry.camera``): the
renderer's projection matrix, the lens's distortion and the image perturbations.

Pixel coordinates: u right, v down, origin at the centre of the top-left pixel (OpenCV).
"""

from __future__ import annotations

import dataclasses
import functools
import math
from concurrent.futures import Future, ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np

from vservo.shared.config import CameraConfig, ConfigError, PerturbationConfig, Scenario
from vservo.shared.geometry.lens import Lens

# A lens whose view needs a pinhole render of more than this many times its own pixels (a
# fisheye of 150°, say) is too wide for a pinhole renderer.
MAX_RENDER_AREA = 4.0
MAX_HALF_ANGLE = math.radians(75.0)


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


NOISE_STEPS = 16  # sensor noise is drawn in sixteenths of a grey level


@functools.lru_cache(maxsize=8)
def _noise_table(sigma: float) -> np.ndarray:
    """σ·Φ⁻¹((k + ½)/65536) for k = 0…65535, in sixteenths of a grey level (65536,) int16:
    a uniform 16-bit draw looked up here is N(0, σ²), quantised to 1/16 grey level, its
    tails cut at ±4.2σ (inverse transform sampling)."""
    from scipy.special import ndtri  # here: the camera of a scenario without noise needs none

    z = ndtri((np.arange(65536) + 0.5) / 65536)
    return np.rint(z * sigma * NOISE_STEPS).astype(np.int16)


def sensor_noise(
    pert: PerturbationConfig, shape: tuple[int, ...], rng: np.random.Generator
) -> np.ndarray | None:
    """The sensor noise of one frame: σ·N(0, 1) per pixel and channel, in sixteenths of a
    grey level (``NOISE_STEPS``), int16 of ``shape`` (H, W, 3), drawn from ``rng`` (seed it
    per frame) by inverse transform sampling: a uniform 16-bit integer per value through
    ``_noise_table`` (a tenth of the time of ``rng.normal``); None for a scenario without
    noise."""
    if pert.noise_sigma <= 0:
        return None
    return _noise_table(pert.noise_sigma)[rng.integers(0, 65536, shape, dtype=np.uint16)]


def perturb(rgb: np.ndarray, pert: PerturbationConfig, noise: np.ndarray | None) -> np.ndarray:
    """The scenario's perturbations applied to a rendered (H, W, 3) uint8 image, in the order a
    camera would see them: illumination (every pixel scaled, saturating at 255, like a change of
    light or exposure), blur, occluding patches, then the sensor noise ``noise``
    (``sensor_noise``: each value rounded to the nearest grey level and clipped to 0…255)."""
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
    if noise is not None:
        if noise.shape != img.shape:
            raise ValueError(f"noise of shape {noise.shape} for an image of {img.shape}")
        # ⌊(16·grey + noise + 8) / 16⌋ = grey + noise/16 rounded, in int16 (at most 255·16 +
        # 4.2·100·16 = 10800: noise_sigma is at most 100)
        acc = img.astype(np.int16)
        acc <<= 4
        acc += noise
        acc += NOISE_STEPS // 2
        acc >>= 4
        img = np.clip(acc, 0, 255, out=acc).astype(np.uint8)
    return np.ascontiguousarray(img)


class FrameNoise:
    """Each frame's sensor noise, from ``numpy.random.default_rng([seed, seq])`` (a frame's
    image does not depend on the frames rendered before it), the next frame's (seq + 1: a
    lockstep run's next) drawn ahead on a thread while the camera waits for its state, off
    the loop's path. What ``take`` returns is what ``sensor_noise`` would, whichever frame
    comes. Use as a context manager."""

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


def simulated_lens(scenario: Scenario) -> Lens:
    """The lens the simulated camera really has: ``perturbations.distortion`` when given (a
    wrong or missing calibration), else the one ``[camera]`` declares."""
    pert, cam = scenario.perturbations, scenario.camera
    if not pert.distortion:
        return Lens.of_config(cam)
    return dataclasses.replace(
        Lens.of_config(cam), model=pert.distortion_model, coefficients=np.array(pert.distortion)
    )


@dataclass(frozen=True)
class LensView:
    """How the simulator draws a distorted lens: it renders ``render``, a pinhole camera with
    the same focal lengths and a field of view wide enough for every pixel of the lens's
    image, and looks each raw pixel up where the lens sees it (``cv2.remap``, bilinear).
    ``map_x``, ``map_y``: (H, W) float32, the render's pixel for each raw one (−1 where the
    lens model cannot invert the pixel: drawn black)."""

    render: CameraConfig
    map_x: np.ndarray
    map_y: np.ndarray

    def apply(self, rendered: np.ndarray) -> np.ndarray:
        """The raw (distorted) (H, W, 3) uint8 image of a render of ``render``."""
        return cv2.remap(
            rendered,
            self.map_x,
            self.map_y,
            cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=(0, 0, 0),
        )


def lens_view(cam: CameraConfig, lens: Lens) -> LensView | None:
    """The render and lookup that draw ``lens`` on a ``cam``-sized image; None for a pinhole.
    ``ConfigError`` for a lens too wide for a pinhole render (beyond 75° off the axis)."""
    if not lens.distorted:
        return None
    v, u = np.mgrid[0 : cam.height, 0 : cam.width]
    raw = np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)
    xy = lens.undistort_normalised(raw)
    valid = np.all(np.isfinite(xy), axis=1)
    if not np.any(valid):
        raise ConfigError(f"camera.distortion: the lens {lens.describe()} inverts no pixel")
    angle = math.atan(float(np.max(np.linalg.norm(xy[valid], axis=1))))
    if angle > MAX_HALF_ANGLE:
        raise ConfigError(
            f"camera.distortion: the lens {lens.describe()} sees {math.degrees(angle):.0f}° "
            "off its axis: too "
            f"wide for the simulator's pinhole render (at most {math.degrees(MAX_HALF_ANGLE):.0f}°)"
        )
    ideal = lens.ideal_from_normalised(np.where(valid[:, None], xy, 0.0))
    lo = np.floor(ideal[valid].min(axis=0)) - 1
    hi = np.ceil(ideal[valid].max(axis=0)) + 1
    width, height = int(hi[0] - lo[0]) + 1, int(hi[1] - lo[1]) + 1
    if width * height > MAX_RENDER_AREA * cam.width * cam.height or max(width, height) > 4096:
        raise ConfigError(
            f"camera.distortion: the lens {lens.describe()} needs a {width}×{height} render for a "
            f"{cam.width}×{cam.height} image: too wide for the simulator"
        )
    render = dataclasses.replace(
        cam, width=width, height=height, cx=cam.cx - lo[0], cy=cam.cy - lo[1], distortion=()
    )
    where = np.where(valid[:, None], ideal - lo, -1.0).astype(np.float32)
    shape = (cam.height, cam.width)
    return LensView(render, where[:, 0].reshape(shape), where[:, 1].reshape(shape))
