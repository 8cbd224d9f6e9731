"""Lens distortion: the camera models of ROS's sensor_msgs/CameraInfo, as OpenCV implements
them, applied to points (never to whole images, which would cost a remap per frame).

A ``Lens`` is the intrinsics K (3, 3), the image size and a distortion model with its
coefficients, named as camera_info and OpenCV name them:

- ``plumb_bob``: Brown–Conrady radial and tangential distortion, (k1, k2, p1, p2, k3)
  (Brown, "Decentering distortion of lenses", Photogrammetric Engineering 1966; OpenCV's
  ``projectPoints``);
- ``rational_polynomial``: (k1, k2, p1, p2, k3, k4, k5, k6), the radial factor a ratio of
  polynomials in r²;
- ``equidistant``: the fisheye model θ_d = θ·(1 + k1·θ² + k2·θ⁴ + k3·θ⁶ + k4·θ⁸) of the
  angle θ from the optical axis (Kannala and Brandt, "A generic camera model and calibration
  method for conventional, wide-angle, and fish-eye lenses", IEEE T-PAMI 2006; OpenCV's
  ``fisheye`` module).

Coordinates: raw pixels are where a point appears in the camera's image; ideal pixels are
where a pinhole camera with the same K would put it (as ROS's image_proc rectifies with
P = K). Both: u right, v down, origin at the centre of the top-left pixel. Undistorting to
ideal pixels keeps every later stage — the homography, its pixel threshold, the interaction
matrix and the pose from the homography — exactly as it is for a pinhole camera.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import cv2
import numpy as np

from vservo.shared.config.scenario import CameraConfig, DistortionModel, check_distortion
from vservo.shared.geometry.camera import intrinsic_matrix, normalise

# OpenCV undistorts the pinhole models by a fixed-point iteration (linear convergence): 20
# steps bring a k1 = −0.25 lens to 1e-8 px in the image corners in 0.3 ms per 1000 points;
# points that are not there yet get ``MORE_ITERATIONS``.
ITERATIONS = 20
MORE_ITERATIONS = 200
RESIDUAL_PX = 1e-3  # an undistorted point must distort back to within this of its pixel
_JACOBIAN_STEP = 1e-4  # normalised units, for the fold test of ``undistort``


def _pixels(a: np.ndarray, what: str) -> np.ndarray:
    a = np.asarray(a, dtype=np.float64)
    if a.ndim != 2 or a.shape[1] != 2:
        raise ValueError(f"{what} must be (N, 2), got {a.shape}")
    return a


@dataclass(frozen=True, eq=False)
class Lens:
    """A camera: ``K`` (3, 3) pixels, ``width`` × ``height`` pixels, and its distortion
    ``model`` with ``coefficients`` (n,) (none: a pinhole). Frozen and compared by value,
    so a change of camera is seen as one."""

    K: np.ndarray
    width: int
    height: int
    model: DistortionModel = "plumb_bob"
    coefficients: np.ndarray = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        K = np.asarray(self.K, dtype=np.float64)
        if K.shape != (3, 3) or not np.all(np.isfinite(K)):
            raise ValueError(f"K must be (3, 3) and finite, got {K.shape}")
        if K[0, 0] <= 0 or K[1, 1] <= 0 or np.any(K[2] != (0.0, 0.0, 1.0)):
            raise ValueError("K must have positive focal lengths and a last row (0, 0, 1)")
        d = np.asarray(self.coefficients, dtype=np.float64).reshape(-1)
        if (why := check_distortion(self.model, d)) is not None:
            raise ValueError(why)
        if self.model == "plumb_bob" and len(d) == 4:
            d = np.append(d, 0.0)
        if not (self.width > 0 and self.height > 0):
            raise ValueError(f"an image of {self.width}×{self.height} pixels")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "coefficients", d)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Lens):
            return NotImplemented
        return (
            (self.width, self.height) == (other.width, other.height)
            and np.array_equal(self.K, other.K)
            and (not self.distorted and not other.distorted or self.model == other.model)
            and np.array_equal(self.effective_coefficients, other.effective_coefficients)
        )

    def __hash__(self) -> int:
        d = self.effective_coefficients
        return hash((self.width, self.height, self.K.tobytes(), d.tobytes()))

    @classmethod
    def of_config(cls, cam: CameraConfig) -> Lens:
        """The lens ``[camera]`` describes."""
        K, d = intrinsic_matrix(cam), np.array(cam.distortion)
        return cls(K, cam.width, cam.height, cam.distortion_model, d)

    def fields(self) -> dict[str, Any]:
        """The fields of a ``shared.messages.Image`` that carry this lens."""
        return {
            "camera_matrix": self.K,
            "distortion": self.coefficients,
            "distortion_model": self.model,
        }

    @property
    def effective_coefficients(self) -> np.ndarray:
        """The coefficients (n,), or none for a lens that does not distort (all zero)."""
        return self.coefficients if self.distorted else np.zeros(0)

    @property
    def distorted(self) -> bool:
        """Whether the lens distorts at all (some coefficient is not zero)."""
        return bool(np.any(self.coefficients != 0))

    @property
    def fisheye(self) -> bool:
        return self.model == "equidistant"

    def describe(self) -> str:
        """One line: the model and its coefficients, or ``pinhole``."""
        if not self.distorted:
            return "pinhole (no distortion)"
        return f"{self.model} [{', '.join(f'{c:.6g}' for c in self.coefficients)}]"

    # --------------------------------------------------------------------- points
    def ideal_from_normalised(self, xy: np.ndarray) -> np.ndarray:
        """Normalised coordinates (N, 2) → ideal pixels (N, 2): u = fx·x + cx, v = fy·y + cy
        (the inverse of ``shared.geometry.camera.normalise``)."""
        xy = _pixels(xy, "normalised points")
        K = self.K
        return np.column_stack([xy[:, 0] * K[0, 0] + K[0, 2], xy[:, 1] * K[1, 1] + K[1, 2]])

    def distort_normalised(self, xy: np.ndarray) -> np.ndarray:
        """Normalised ideal points (N, 2) → raw pixels (N, 2): where this lens images them.
        The models' closed forms, as OpenCV's ``projectPoints`` and ``fisheye.distortPoints``
        write them (a test holds the two to 1e-9 px)."""
        xy = _pixels(xy, "normalised points")
        return self.ideal_from_normalised(self._distorted(xy) if self.distorted else xy)

    def _distorted(self, xy: np.ndarray) -> np.ndarray:
        """Normalised ideal (N, 2) → normalised distorted (N, 2)."""
        x, y = xy[:, 0], xy[:, 1]
        r2 = x * x + y * y
        d = self.coefficients
        if self.fisheye:
            r = np.sqrt(r2)
            theta = np.arctan(r)
            t2 = theta * theta
            theta_d = theta * (1 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))
            with np.errstate(invalid="ignore", divide="ignore"):
                scale = np.where(r > 1e-12, theta_d / r, 1.0)
            return xy * scale[:, None]
        k1, k2, p1, p2, k3 = d[:5]
        radial = 1 + r2 * (k1 + r2 * (k2 + r2 * k3))
        if len(d) == 8:
            radial = radial / (1 + r2 * (d[5] + r2 * (d[6] + r2 * d[7])))
        xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y
        return np.column_stack([xd, yd])

    def distort(self, uv: np.ndarray) -> np.ndarray:
        """Ideal pixels (N, 2) → raw pixels (N, 2)."""
        return self.distort_normalised(normalise(uv, self.K))

    def _undistort_normalised(self, uv: np.ndarray, iterations: int) -> np.ndarray:
        src = np.ascontiguousarray(uv.reshape(-1, 1, 2))
        if self.fisheye:
            criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, iterations, 1e-12)
            out = cv2.fisheye.undistortPoints(
                src, self.K, self.coefficients, None, None, None, criteria
            )
        else:
            criteria = (cv2.TERM_CRITERIA_COUNT, iterations, 0.0)
            undistort = getattr(cv2, "undistortPointsIter", None)  # OpenCV 4's name
            if undistort is not None:
                out = undistort(src, self.K, self.coefficients, None, None, criteria)
            else:
                out = cv2.undistortPoints(
                    src, self.K, self.coefficients, None, None, None, criteria
                )
        return out.reshape(-1, 2).astype(np.float64)

    def undistort_normalised(self, uv: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) → normalised ideal points (N, 2). A pixel the lens model cannot
        invert — outside the domain where the model is one-to-one (past the fold of a strong
        barrel polynomial), or where the iteration does not converge — comes back as a row of
        NaN, never as a wrong point."""
        uv = _pixels(uv, "raw pixels")
        if len(uv) == 0:
            return np.zeros((0, 2))
        if not self.distorted:
            return normalise(uv, self.K)
        xy = self._undistort_normalised(uv, ITERATIONS)
        bad = self._invalid(xy, uv)
        if np.any(bad):
            xy[bad] = self._undistort_normalised(uv[bad], MORE_ITERATIONS)
            bad = self._invalid(xy, uv)
            xy[bad] = np.nan
        return xy

    def undistort(self, uv: np.ndarray) -> np.ndarray:
        """Raw pixels (N, 2) → ideal pixels (N, 2) (NaN where ``undistort_normalised`` says)."""
        return self.ideal_from_normalised(self.undistort_normalised(uv))

    def _invalid(self, xy: np.ndarray, uv: np.ndarray) -> np.ndarray:
        """(N,) bool: the normalised ``xy`` does not distort back onto ``uv``, or lies where
        the model folds over (the Jacobian of the distortion is not positive)."""
        finite = np.all(np.isfinite(xy), axis=1)
        out = ~finite
        if not np.any(finite):
            return out
        p = xy[finite]
        n, h = len(p), _JACOBIAN_STEP
        moved = self.distort_normalised(np.vstack([p, p + (h, 0.0), p + (0.0, h)]))
        back = moved[:n]
        residual = np.linalg.norm(back - uv[finite], axis=1)
        du, dv = (moved[n : 2 * n] - back) / h, (moved[2 * n :] - back) / h
        det = du[:, 0] * dv[:, 1] - du[:, 1] * dv[:, 0]
        out[finite] = ~((residual <= RESIDUAL_PX) & (det > 0))
        return out


def lens_of(image: Any) -> Lens:
    """The lens a ``shared.messages.Image`` says took it (its ``camera_matrix``,
    ``distortion``, ``distortion_model`` and the size of its ``pixels``); ``ValueError`` for
    one that is not a camera."""
    h, w = image.pixels.shape[:2]
    return Lens(image.camera_matrix, w, h, image.distortion_model, image.distortion)
