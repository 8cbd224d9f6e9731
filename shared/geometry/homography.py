"""Homographies applied to image points (Hartley and Zisserman, "Multiple View Geometry",
ch. 4): x' ~ H·x in homogeneous coordinates."""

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
