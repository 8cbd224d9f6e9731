"""Feature detectors behind one interface.

``surf`` is our own (``shared/vision/surf.py``, the paper's detector); ``sift`` and ``orb``
are OpenCV's. Keypoints come back in a canonical order (strongest first,
ties broken by position) so that results never depend on how many threads OpenCV used.
Pixel coordinates: x right, y down, origin at the centre of the top-left pixel.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np

from vservo.shared.config import FeaturesConfig
from vservo.shared.geometry.lens import Lens
from vservo.shared.vision import surf

DETECTORS = ("surf", "sift", "orb")


@dataclass(frozen=True)
class Features:
    """``xy`` (N, 2) float32 pixels; ``descriptors`` (N, D) float32 (SURF 64, SIFT 128) or
    uint8 (ORB, binary); ``response`` (N,) float32; ``laplacian`` (N,) int8 ±1 sign of the
    Laplacian (SURF only, else None); rows strongest first."""

    xy: np.ndarray
    descriptors: np.ndarray
    response: np.ndarray
    laplacian: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.xy.shape[0])

    @property
    def binary(self) -> bool:
        return self.descriptors.dtype == np.uint8

    def undistorted(self, lens: Lens) -> Features:
        """These features with ``xy`` in ``lens``'s ideal pixels (``Lens.undistort``), in the
        same order; a keypoint the lens model cannot invert is dropped."""
        if not lens.distorted:
            return self
        ideal = lens.undistort(self.xy)
        keep = np.all(np.isfinite(ideal), axis=1)
        return Features(
            np.ascontiguousarray(ideal[keep], dtype=np.float32),
            self.descriptors[keep],
            self.response[keep],
            None if self.laplacian is None else self.laplacian[keep],
        )


def to_gray(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) RGB or (H, W) uint8 → (H, W) uint8; anything else raises ``ValueError``."""
    image = np.asarray(image)
    if image.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got {image.dtype}")
    if image.ndim == 2:
        gray = image
    elif image.ndim == 3 and image.shape[2] == 3:
        gray = cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)
    else:
        raise ValueError(f"expected (H, W) or (H, W, 3), got {image.shape}")
    if min(gray.shape) < 16:
        raise ValueError(f"image {gray.shape[1]}x{gray.shape[0]} is too small for features")
    return gray


class Detector:
    """Detect and describe with ``surf`` (ours), ``sift`` or ``orb`` (OpenCV), at most
    ``max_features`` keypoints, the strongest; ``surf_initial_step``: SURF's sampling step in
    its first octave, ``threads`` its kernels' threads (``shared.vision.surf.SurfParams``)."""

    def __init__(
        self, name: str, max_features: int = 1500, surf_initial_step: int = 1, threads: int = 1
    ) -> None:
        self._impl: cv2.Feature2D | None = None
        if name == "surf":
            self._surf = surf.SurfParams(
                max_features=max_features, initial_step=surf_initial_step, threads=threads
            )
            surf.warm_up()  # load the compiled kernels now, not on the first frame
        elif name == "sift":
            self._impl = cv2.SIFT.create(nfeatures=max_features)
        elif name == "orb":
            self._impl = cv2.ORB.create(nfeatures=max_features)
        else:
            raise ValueError(f"unknown detector {name!r} (available: {', '.join(DETECTORS)})")
        self.name = name

    @classmethod
    def of(cls, config: FeaturesConfig) -> Detector:
        """The detector a scenario's ``[features]`` asks for."""
        return cls(config.detector, config.max_features, config.surf_initial_step, config.threads)

    def detect_and_describe(self, image: np.ndarray) -> Features:
        gray = to_gray(image)
        if self._impl is None:
            f = surf.detect_and_describe(gray, self._surf)  # already in canonical order
            return Features(f.xy, f.descriptors, f.response, f.laplacian)
        keypoints, descriptors = self._impl.detectAndCompute(gray, None)
        n = len(keypoints)
        if n == 0 or descriptors is None:
            width = 32 if self.name == "orb" else 128
            dtype = np.uint8 if self.name == "orb" else np.float32
            return Features(
                np.zeros((0, 2), np.float32), np.zeros((0, width), dtype), np.zeros(0, np.float32)
            )
        xy = np.array([k.pt for k in keypoints], dtype=np.float32).reshape(n, 2)
        response = np.array([k.response for k in keypoints], dtype=np.float32)
        size = np.array([k.size for k in keypoints], dtype=np.float32)
        angle = np.array([k.angle for k in keypoints], dtype=np.float32)
        # Canonical order: response descending, then y, x, size, angle (lexsort: last key first).
        order = np.lexsort((angle, size, xy[:, 0], xy[:, 1], -response))
        return Features(
            np.ascontiguousarray(xy[order]),
            np.ascontiguousarray(descriptors[order]),
            np.ascontiguousarray(response[order]),
        )
