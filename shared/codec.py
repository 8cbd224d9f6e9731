"""Image encodings shared by everything that turns pixels into bytes and back: the camera
services (``camera.encoding``), the message decoder, the recorder and the reader all call
these two functions, so that a JPEG frame decodes to the very same pixels wherever it is
decoded (one decoder: OpenCV's libjpeg)."""

from __future__ import annotations

import cv2
import numpy as np


def encode_jpeg(rgb: np.ndarray, quality: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB → the JPEG file's bytes as (n,) uint8, at ``quality`` 1…100."""
    ok, buf = cv2.imencode(
        ".jpg", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, int(quality)]
    )
    if not ok:
        raise ValueError("JPEG encoding failed")
    return np.asarray(buf, dtype=np.uint8).reshape(-1)


def decode_image(data: bytes | np.ndarray) -> np.ndarray:
    """An encoded image (JPEG or PNG bytes) → (H, W, 3) uint8 RGB; ``ValueError`` if the bytes
    are not an image OpenCV can read."""
    buf = np.frombuffer(data, np.uint8) if isinstance(data, bytes | bytearray) else data
    bgr = cv2.imdecode(np.ascontiguousarray(buf, dtype=np.uint8), cv2.IMREAD_COLOR)
    if bgr is None:
        raise ValueError("not a JPEG or PNG image")
    return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
