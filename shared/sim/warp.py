"""The planar renderer: the target alone, drawn by its exact homography.

A plane seen by a pinhole camera is a homography of the plane (Hartley & Zisserman,
*Multiple View Geometry*, §2.3 and §8.1: x = K·[r1 r2 t]·(X, Y, 1)ᵀ): where the target is all
that is in view (an empty room, a planar robot), its texture warped by that homography is the
image, with no rasterisation. One ``cv2.warpPerspective`` at 640×480 takes about 2 ms
against 20–35 ms for pybullet's OpenGL renderer on llvmpipe.

What it draws as pybullet's OpenGL renderer (``camera.renderer = "egl"``) does, measured in
``tests/test_scene.py``: the same background colour, the target's texture times the constant
shade that renderer's light gives a plane facing it, the same one-sided quad (seen from
behind it is not drawn) and near/far planes. Minification is filtered as a mipmap does: the
texture is taken from the finest level of its Gaussian pyramid (``cv2.pyrDown``) with at
most two texels per pixel at the visible part's centre, bilinearly. Pixel coordinates: u
right, v down, origin at the centre of the top-left pixel (OpenCV).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

# pybullet's OpenGL renderer clears to this colour (RGB) and shades a target facing its
# light by this factor (measured: tests/test_scene.py).
BACKGROUND_RGB = (178, 178, 204)
SHADE = 0.907
MIN_LEVEL_TEXELS = 16  # the coarsest pyramid level kept


def _clip_near_far(corners_c: np.ndarray, near: float, far: float) -> np.ndarray:
    """The part (M, 3) of the convex polygon ``corners_c`` (N, 3), camera frame, between the
    planes z = near and z = far (Sutherland–Hodgman, one pass per plane)."""
    poly = np.asarray(corners_c, dtype=np.float64)
    for bound, keep_below in ((near, False), (far, True)):
        if len(poly) == 0:
            break
        out: list[np.ndarray] = []
        for a, b in zip(poly, np.roll(poly, -1, axis=0), strict=True):
            a_in = a[2] <= bound if keep_below else a[2] >= bound
            b_in = b[2] <= bound if keep_below else b[2] >= bound
            if a_in:
                out.append(a)
            if a_in != b_in:
                s = (bound - a[2]) / (b[2] - a[2])
                out.append(a + s * (b - a))
        poly = np.array(out).reshape(-1, 3)
    return poly


class PlanarWarp:
    """Draw a rectangular textured target on a ``width``×``height`` image of intrinsics
    ``K`` (3, 3). ``texture``: (h, w, 3) uint8 RGB, row 0 at the target's top, spanning it
    edge to edge. ``near``, ``far``: the clipping planes (m)."""

    def __init__(
        self,
        texture: np.ndarray,
        K: np.ndarray,
        width: int,
        height: int,
        near: float,
        far: float,
    ) -> None:
        if texture.ndim != 3 or texture.shape[2] != 3 or texture.dtype != np.uint8:
            raise ValueError(
                f"texture: expected (h, w, 3) uint8, got {texture.shape} {texture.dtype}"
            )
        K = np.asarray(K, dtype=np.float64)
        if K.shape != (3, 3):
            raise ValueError(f"K: expected (3, 3), got {K.shape}")
        self.K, self.size, self.near, self.far = K, (int(width), int(height)), near, far
        shade = np.clip(np.rint(np.arange(256) * SHADE), 0, 255).astype(np.uint8)
        self.levels = [cv2.LUT(np.ascontiguousarray(texture), shade)]
        while min(self.levels[-1].shape[:2]) >= 2 * MIN_LEVEL_TEXELS:
            self.levels.append(cv2.pyrDown(self.levels[-1]))
        self._texels = texture.shape[1], texture.shape[0]  # w, h
        self._background = np.empty((int(height), int(width), 3), np.uint8)
        self._background[:] = BACKGROUND_RGB

    def render(self, corners_c: np.ndarray) -> np.ndarray:
        """The image (height, width, 3) uint8 RGB of the target whose corners are
        ``corners_c`` (4, 3), m, camera frame (x right, y down, z forward): the texture's
        top-left, top-right, bottom-right and bottom-left corners."""
        corners_c = np.asarray(corners_c, dtype=np.float64)
        if corners_c.shape != (4, 3):
            raise ValueError(f"corners_c: expected (4, 3), got {corners_c.shape}")
        # One-sided, as the rasteriser's culled quad: its front faces the camera when the
        # corners wind clockwise in the image (x right, y down), i.e. the normal (TR − TL) ×
        # (BL − TL) points away from the camera's centre.
        normal = np.cross(corners_c[1] - corners_c[0], corners_c[3] - corners_c[0])
        if float(normal @ corners_c[0]) <= 0.0:
            return self._background.copy()
        visible = _clip_near_far(corners_c, self.near, self.far)
        if len(visible) < 3:
            return self._background.copy()
        clipped = not (len(visible) == 4 and np.allclose(visible, corners_c))
        # The homography texture → image: H = K·[ex ey origin]·A, with A texel → the plane's
        # own coordinates (s, t) ∈ [0, 1]² and the plane origin + s·ex + t·ey, from the 3-D
        # corners, so that it holds where a corner is behind the camera too.
        origin, ex, ey = corners_c[0], corners_c[1] - corners_c[0], corners_c[3] - corners_c[0]
        w, h = self._texels
        A = np.array([[1.0 / w, 0.0, 0.5 / w], [0.0, 1.0 / h, 0.5 / h], [0.0, 0.0, 1.0]])
        H = self.K @ np.column_stack([ex, ey, origin]) @ A
        level = self._level(H, visible, ex, ey, origin, w, h)
        scale = np.diag([2.0**level, 2.0**level, 1.0])  # pyrDown's texel i sits at 2i
        warped = cv2.warpPerspective(
            self.levels[level],
            H @ scale,
            self.size,
            flags=cv2.INTER_LINEAR,
            borderMode=cv2.BORDER_CONSTANT,
            borderValue=BACKGROUND_RGB,
        )
        if not clipped:
            return warped
        # Part of the quad is behind the near plane (or beyond the far one): the warp also
        # maps rays that meet the plane behind the camera; keep the visible polygon only.
        mask = np.zeros(self.size[::-1], np.uint8)
        cv2.fillConvexPoly(
            mask, np.rint(self._project(visible) * 16).astype(np.int32), 1, cv2.LINE_8, 4
        )
        out = self._background.copy()
        np.copyto(out, warped, where=mask[:, :, None].astype(bool))
        return out

    def _project(self, points_c: np.ndarray) -> np.ndarray:
        p = points_c @ self.K.T
        return p[:, :2] / p[:, 2:3]

    def _level(
        self,
        H: np.ndarray,
        visible: np.ndarray,
        ex: np.ndarray,
        ey: np.ndarray,
        origin: np.ndarray,
        w: float,
        h: float,
    ) -> int:
        """The finest pyramid level with at most two texels per pixel at the centre of the
        visible part of the target (texels per pixel: 1/√|det J| of the texture → image map)."""
        centre = visible.mean(axis=0)
        # the centre in texel coordinates: solve origin + s·ex + t·ey = centre (in the plane)
        st, *_ = np.linalg.lstsq(np.column_stack([ex, ey]), centre - origin, rcond=None)
        c = np.array([st[0] * w - 0.5, st[1] * h - 0.5, 1.0])
        p = H @ c
        J = (H[:2, :2] * p[2] - np.outer(p[:2], H[2, :2])) / p[2] ** 2
        det = abs(float(np.linalg.det(J)))
        if det <= 0.0 or not math.isfinite(det):
            return 0
        texels_per_pixel = 1.0 / math.sqrt(det)
        level = int(math.floor(math.log2(texels_per_pixel))) if texels_per_pixel > 1 else 0
        return min(max(level, 0), len(self.levels) - 1)
