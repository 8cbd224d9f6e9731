"""Homographies of a planar target: applied to image points (Hartley and Zisserman,
"Multiple View Geometry", ch. 4: x' ~ H·x in homogeneous coordinates), and the depths they
give (the Euclidean homography He = R + t·n*ᵀ/d*: Malis and Chaumette, "2 1/2 D visual
servoing", IEEE T-RA 1999)."""

from __future__ import annotations

import numpy as np

AT_INFINITY = 1e-9  # |w| at or below this: the point is sent to infinity


def transfer(H: np.ndarray, xy: np.ndarray) -> np.ndarray:
    """Points ``xy`` (N, 2) through the homography ``H`` (3, 3): (N, 2), in the units H maps
    between (pixels for a pixel homography). A point that H sends to infinity (|w| ≤
    ``AT_INFINITY``, or not finite) comes back as a row of NaN. Raises ``ValueError`` for
    other shapes."""
    H = np.asarray(H, dtype=np.float64)
    xy = np.asarray(xy, dtype=np.float64)
    if H.shape != (3, 3):
        raise ValueError(f"a homography must be (3, 3), got {H.shape}")
    if xy.ndim != 2 or xy.shape[1] != 2:
        raise ValueError(f"points must be (N, 2), got {xy.shape}")
    if len(xy) == 0:
        return np.zeros((0, 2))
    p = np.column_stack([xy, np.ones(len(xy))]) @ H.T
    with np.errstate(divide="ignore", invalid="ignore"):
        q = p[:, :2] / p[:, 2:3]
    bad = ~(np.abs(p[:, 2]) > AT_INFINITY) | ~np.isfinite(q).all(axis=1)
    q[bad] = np.nan
    return q


def plane_depths(xy: np.ndarray, normal: np.ndarray, distance: float) -> np.ndarray:
    """Depth Z of the points where the rays through ``xy`` (N, 2, normalised) meet the plane
    nᵀX = d (camera frame, n unit, d > 0 m): Z = d / (nᵀ·(x, y, 1))."""
    rays = np.column_stack([xy, np.ones(len(xy))])
    denom = rays @ np.asarray(normal, dtype=np.float64)
    with np.errstate(divide="ignore"):
        z = distance / denom
    return np.where(denom > 1e-9, z, np.nan)


def euclidean_homography(H_pixels: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """The Euclidean homography He = K⁻¹·H·K (desired → current normalised coordinates),
    scaled so that its middle singular value is 1 and it maps points in front to points in
    front — then He = R + t·n*ᵀ/d* exactly. None if H is degenerate."""
    if H_pixels is None or not np.all(np.isfinite(H_pixels)):
        return None
    He = np.linalg.inv(K) @ H_pixels @ K
    s = np.linalg.svd(He, compute_uv=False)
    if s[1] <= 1e-12:
        return None
    He = He / s[1]
    if He[2, 2] < 0:  # the desired optical axis point must map in front of the camera
        He = -He
    return He


def depths_from_homography(
    He: np.ndarray, xy_desired: np.ndarray, z_desired: np.ndarray
) -> np.ndarray:
    """Current depths of planar points from the Euclidean homography.

    A point on the plane is X* = Z*·(x*, y*, 1) in the desired frame and X = R·X* + t =
    He·X* in the current one (since n*ᵀX* = d*), so Z = Z*·(He·(x*, y*, 1))₃."""
    rays = np.column_stack([xy_desired, np.ones(len(xy_desired))])
    return z_desired * (rays @ He[2])


def planar_pose(He: np.ndarray, distance_m: float) -> np.ndarray | None:
    """The current camera's ground pose (x_m, z_m, theta_rad) — in the desired camera's
    ground frame (``shared.geometry.kinematics``) — from the Euclidean homography He (3, 3)
    of a target plane whose normal is the desired optical axis, ``distance_m`` = d* ahead.

    With n* = (0, 0, 1), He = R + t·n*ᵀ/d*: its first column is R's (cos θ, 0, sin θ) for a
    rotation θ about y, and t = d*·(He[:, 2] − R[:, 2]); the camera sits at −Rᵀ·t. This is
    the decomposition with a known normal of homography-based planar servoing (Fang, Dixon,
    Dawson and Chawda, "Homography-based visual servo regulation of mobile robots", IEEE
    T-SMC-B 2005), unique where the general one has two solutions. None when He is not a
    planar motion's (|He[1, 1] − 1| > 0.2: the camera rolled, pitched or rose)."""
    He = np.asarray(He, dtype=np.float64)
    if He.shape != (3, 3):
        raise ValueError(f"a homography must be (3, 3), got {He.shape}")
    if not np.all(np.isfinite(He)) or abs(He[1, 1] - 1.0) > 0.2 or distance_m <= 0:
        return None
    theta = float(np.arctan2(He[2, 0], He[0, 0]))
    c, s = np.cos(theta), np.sin(theta)
    R = np.array([[c, 0.0, -s], [0.0, 1.0, 0.0], [s, 0.0, c]])
    t = distance_m * (He[:, 2] - R[:, 2])
    p = -R.T @ t
    return np.array([p[0], p[2], theta])


def homography_pose(He: np.ndarray, distance_m: float) -> np.ndarray | None:
    """cMcd (4, 4): the desired camera's frame in the current one, from the Euclidean
    homography He (3, 3) (``euclidean_homography``) of a target plane whose normal is the
    desired optical axis, ``distance_m`` = d* ahead: with n* = (0, 0, 1), He = R + t·n*ᵀ/d*,
    so R's first two columns are He's, its third their cross product (the nearest rotation,
    through the SVD), and t = d*·(He[:, 2] − R[:, 2]) — the decomposition with a known normal,
    unique where the general one has two solutions (Malis and Chaumette, "2 1/2 D visual
    servoing", IEEE T-RA 1999). A point X* of the desired frame is R·X* + t in the current
    one; the current camera sits at −Rᵀ·t in the desired frame. None if He is not finite or
    ``distance_m`` ≤ 0."""
    He = np.asarray(He, dtype=np.float64)
    if He.shape != (3, 3):
        raise ValueError(f"a homography must be (3, 3), got {He.shape}")
    if not np.all(np.isfinite(He)) or distance_m <= 0:
        return None
    r1, r2 = He[:, 0], He[:, 1]
    U, _, Vt = np.linalg.svd(np.column_stack([r1, r2, np.cross(r1, r2)]))
    R = U @ np.diag([1.0, 1.0, np.linalg.det(U @ Vt)]) @ Vt
    T = np.eye(4)
    T[:3, :3] = R
    T[:3, 3] = distance_m * (He[:, 2] - R[:, 2])
    return T
