"""The pinhole camera: intrinsics, projection and normalised coordinates.

Pixel coordinates: u right, v down, origin at the centre of the top-left pixel (OpenCV).
Camera frame: x right, y down, z forward, metres.
"""

from __future__ import annotations

import numpy as np

from shared.config import CameraConfig, TargetConfig


def _points(a: np.ndarray, dim: int, what: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != dim:
        raise ValueError(f"{what} must be (N, {dim}), got {a.shape}")
    return a


def intrinsic_matrix(cam: CameraConfig) -> np.ndarray:
    """K (3, 3) from the camera configuration (pixels)."""
    return np.array([[cam.fx, 0.0, cam.cx], [0.0, cam.fy, cam.cy], [0.0, 0.0, 1.0]])


def normalise(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Pixels (N, 2) → normalised coordinates (N, 2): x = (u − cx)/fx, y = (v − cy)/fy."""
    uv = _points(uv, 2, "pixels")
    return np.column_stack([(uv[:, 0] - K[0, 2]) / K[0, 0], (uv[:, 1] - K[1, 2]) / K[1, 1]])


def project(points_c: np.ndarray, K: np.ndarray) -> np.ndarray:
    """Camera-frame points (N, 3) in metres, Z > 0, → pixels (N, 2)."""
    p = _points(points_c, 3, "camera-frame points")
    return np.column_stack(
        [K[0, 0] * p[:, 0] / p[:, 2] + K[0, 2], K[1, 1] * p[:, 1] / p[:, 2] + K[1, 2]]
    )


def target_corners(target: TargetConfig) -> np.ndarray:
    """The target's corners (4, 3) in metres in the ground frame, which is the desired
    camera's frame (x right, y down, z forward): top-left, top-right, bottom-right,
    bottom-left as the desired camera sees them."""
    hw, hh = target.width_m / 2, target.height_m / 2
    return np.array(
        [
            [-hw, -hh, target.distance_m],
            [hw, -hh, target.distance_m],
            [hw, hh, target.distance_m],
            [-hw, hh, target.distance_m],
        ]
    )
