"""Interaction matrices of image points (the paper's eqs. 7, 14–16; Chaumette and Hutchinson,
"Visual servo control, Part I", IEEE RAM 2006).

Frames: camera x right, y down, z forward (OpenCV). Points are in normalised image coordinates
x = (u − cx)/fx, y = (v − cy)/fy; depths Z in metres along the optical axis. The camera twist
V = (vx, vy, vz, ωx, ωy, ωz) is expressed in the current camera frame (m/s, rad/s).
"""

from __future__ import annotations

import numpy as np

# Columns of the 6-DOF twist kept by the paper's planar robot: vx, vz, ωy (eqs. 15–16).
PLANAR3_COLUMNS = (0, 2, 4)
# All six, for a camera that moves freely (an arm's flange).
CAMERA6_COLUMNS = (0, 1, 2, 3, 4, 5)


def _check_points(xy: np.ndarray, depth: np.ndarray | float) -> tuple[np.ndarray, np.ndarray]:
    xy = np.asarray(xy, dtype=np.float64)
    z = np.broadcast_to(np.asarray(depth, dtype=np.float64), xy.shape[:1])
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"points must be (N, 2), got {xy.shape}")
    if not (np.all(np.isfinite(xy)) and np.all(np.isfinite(z))):
        raise ValueError("points and depths must be finite")
    if np.any(z <= 0):
        raise ValueError("depths must be > 0 (points in front of the camera)")
    return xy, z


def point_interaction(xy: np.ndarray, depth: np.ndarray | float) -> np.ndarray:
    """Stacked interaction matrix of N points, (2N, 6), so that ṡ = L·V.

    ``xy``: (N, 2) normalised coordinates; ``depth``: (N,) or scalar Z > 0 in metres.
    Row 2i is ẋ_i, row 2i+1 is ẏ_i (eq. 7 with the signs of the standard derivation).
    """
    xy, z = _check_points(xy, depth)
    x, y = xy[:, 0], xy[:, 1]
    inv_z = 1.0 / z
    n = xy.shape[0]
    L = np.empty((2 * n, 6))
    L[0::2] = np.column_stack([-inv_z, np.zeros(n), x * inv_z, x * y, -(1 + x * x), y])
    L[1::2] = np.column_stack([np.zeros(n), -inv_z, y * inv_z, 1 + y * y, -x * y, -x])
    return L


def planar3_interaction(xy: np.ndarray, depth: np.ndarray | float) -> np.ndarray:
    """The paper's 3-DOF reduction, (2N, 3), columns (vx, vz, ωy):
    Lx = [−1/Z, x/Z, −(1+x²)], Ly = [0, y/Z, −x·y] (eqs. 15–16; the paper prints +1/Z)."""
    return point_interaction(xy, depth)[:, PLANAR3_COLUMNS]
