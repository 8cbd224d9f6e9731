"""Camera calibration files: the YAML that ROS's camera_calibration writes (``ost.yaml``,
also read and written by camera_info_manager and camera_calibration_parsers), and OpenCV's
FileStorage YAML (``!!opencv-matrix`` entries under a ``%YAML:1.0`` or, from OpenCV 5,
``%YAML 1.2`` header, as OpenCV's calibration sample writes it). Either gives the image size,
K and the lens distortion as ``[camera]`` names them."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from vservo.shared.config.toml import ConfigError

# OpenCV's own YAML tags its matrices; ROS's is plain YAML.
OPENCV_MATRIX = "!!opencv-matrix"


class CalibrationError(ConfigError):
    """A calibration file that cannot be read as a camera's."""


def _matrix(entry: Any, name: str, shape: tuple[int, ...]) -> np.ndarray:
    """A ROS ``{rows, cols, data}`` entry as an array, checked against ``shape`` (a 1-row
    distortion vector may have any length)."""
    if not isinstance(entry, dict) or "data" not in entry:
        raise CalibrationError(f"{name} must be a table with rows, cols and data")
    data = np.asarray(entry["data"], dtype=np.float64).reshape(-1)
    rows, cols = int(entry.get("rows", 1)), int(entry.get("cols", len(data)))
    if rows * cols != len(data):
        raise CalibrationError(f"{name}: {len(data)} numbers for {rows}×{cols}")
    if shape and (rows, cols) != shape:
        raise CalibrationError(f"{name} is {rows}×{cols}, expected {shape[0]}×{shape[1]}")
    return data


def _model(name: str, coefficients: np.ndarray, fisheye: bool = False) -> str:
    if name:
        return name
    if fisheye:
        return "equidistant"
    return "rational_polynomial" if len(coefficients) == 8 else "plumb_bob"


def _ros(text: str) -> dict[str, Any]:
    import yaml

    try:
        doc = yaml.safe_load(text)
    except yaml.YAMLError as exc:
        raise CalibrationError(f"not valid YAML ({exc})") from None
    if not isinstance(doc, dict):
        raise CalibrationError("expected a YAML mapping (image_width, camera_matrix, …)")
    for key in ("image_width", "image_height", "camera_matrix"):
        if key not in doc:
            raise CalibrationError(f"no {key} (a ROS camera_calibration file has it)")
    k = _matrix(doc["camera_matrix"], "camera_matrix", (3, 3))
    d = np.zeros(0)
    if "distortion_coefficients" in doc:
        d = _matrix(doc["distortion_coefficients"], "distortion_coefficients", ())
    model = str(doc.get("distortion_model") or doc.get("camera_model") or "")
    return {
        "size": (doc["image_width"], doc["image_height"]),
        "k": k,
        "d": d,
        "model": _model(model, d),
    }


def _opencv(path: Path) -> dict[str, Any]:
    import cv2

    storage = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        if not storage.isOpened():
            raise CalibrationError("OpenCV cannot read it as FileStorage YAML")

        def first(*names: str) -> Any:
            for n in names:
                node = storage.getNode(n)
                if not node.empty():
                    return node
            return None

        width, height = first("image_width", "width"), first("image_height", "height")
        k = first("camera_matrix", "cameraMatrix", "K")
        if width is None or height is None or k is None:
            raise CalibrationError("no image_width, image_height or camera_matrix")
        kmat = k.mat()
        if kmat is None or kmat.shape != (3, 3):
            raise CalibrationError("camera_matrix is not a 3×3 !!opencv-matrix")
        dist = first("distortion_coefficients", "dist_coeffs", "distCoeffs", "D")
        dmat = dist.mat() if dist is not None else None
        d = np.zeros(0) if dmat is None else np.asarray(dmat, np.float64).reshape(-1)
        fisheye = first("fisheye_model")
        is_fisheye = fisheye is not None and bool(fisheye.real())
        model_node = first("distortion_model")
        model = model_node.string() if model_node is not None else ""
        return {
            "size": (int(width.real()), int(height.real())),
            "k": kmat.reshape(-1),
            "d": d,
            "model": _model(model, d, is_fisheye),
        }
    finally:
        storage.release()


def read_calibration(path: Path) -> dict[str, Any]:
    """``[camera]``'s fields from a calibration file: ``width``, ``height``, ``fx``, ``fy``,
    ``cx``, ``cy``, ``distortion_model``, ``distortion``. ``CalibrationError`` (a
    ``ConfigError``) saying what is wrong with it."""
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CalibrationError("no such file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"cannot read it ({exc})") from None
    values = _opencv(path) if OPENCV_MATRIX in text else _ros(text)
    k = values["k"]
    if not np.all(np.isfinite(k)) or k[1] != 0 or k[3] != 0 or tuple(k[6:]) != (0, 0, 1):
        raise CalibrationError("camera_matrix must be [fx, 0, cx, 0, fy, cy, 0, 0, 1] (no skew)")
    width, height = values["size"]
    if not (isinstance(width, int) and isinstance(height, int)):
        raise CalibrationError("image_width and image_height must be integers")
    return {
        "width": width,
        "height": height,
        "fx": float(k[0]),
        "fy": float(k[4]),
        "cx": float(k[2]),
        "cy": float(k[5]),
        "distortion_model": values["model"],
        "distortion": tuple(float(c) for c in values["d"]),
    }
