"""The pinhole camera: intrinsics, projection and normalised coordinates.

Pixel coordinates: u right, v down, origin at the centre of the top-left pixel (OpenCV).
Camera frame: x right, y down, z forward, metres.
"""

from __future__ import annotations

import cv2
import numpy as np

from vservo.shared.config import CameraConfig, TargetConfig
from vservo.shared.geometry.kinematics import ground_to_camera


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


def target_in_view(pose: np.ndarray, target: TargetConfig, cam: CameraConfig) -> float:
    """``visible_fraction`` of the target seen from the ground pose (x_m, z_m, theta_rad)."""
    return visible_fraction(ground_to_camera(target_corners(target), pose), cam)


def _clip(polygon: np.ndarray, axis: int, bound: float, keep_below: bool) -> np.ndarray:
    """One Sutherland–Hodgman step: the part of the convex ``polygon`` (M, 2) on one side of
    the line ``p[axis] = bound``."""
    out = []
    n = len(polygon)
    for i in range(n):
        a, b = polygon[i], polygon[(i + 1) % n]
        da, db = a[axis] - bound, b[axis] - bound
        a_in, b_in = (da <= 0, db <= 0) if keep_below else (da >= 0, db >= 0)
        if a_in:
            out.append(a)
        if a_in != b_in:
            out.append(a + (b - a) * (da / (da - db)))
    return np.array(out).reshape(-1, 2)


def _area(polygon: np.ndarray) -> float:
    if len(polygon) < 3:
        return 0.0
    x, y = polygon[:, 0], polygon[:, 1]
    return 0.5 * abs(float(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1))))


def visible_fraction(corners_c: np.ndarray, cam: CameraConfig) -> float:
    """The fraction (0…1) of a planar quadrilateral target's surface inside the image:
    ``corners_c`` (4, 3) its corners in the camera frame (metres). The image of the target
    is clipped to the image rectangle and mapped back onto the target plane through the
    inverse of its homography, where the areas compare. 0 when a corner is behind the
    camera."""
    corners_c = _points(corners_c, 3, "target corners")
    if corners_c.shape[0] != 4:
        raise ValueError(f"a quadrilateral target has 4 corners, got {corners_c.shape[0]}")
    if np.any(corners_c[:, 2] <= 0):
        return 0.0
    K = intrinsic_matrix(cam)
    image = project(corners_c, K)
    poly = image
    for axis, bound, below in (
        (0, -0.5, False),
        (0, cam.width - 0.5, True),
        (1, -0.5, False),
        (1, cam.height - 0.5, True),
    ):
        poly = _clip(poly, axis, bound, below)
        if len(poly) == 0:
            return 0.0
    unit = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
    to_unit = cv2.getPerspectiveTransform(image.astype(np.float32), unit.astype(np.float32))
    back = np.column_stack([poly, np.ones(len(poly))]) @ to_unit.T
    return min(1.0, _area(back[:, :2] / back[:, 2:3]))
