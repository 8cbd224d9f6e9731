"""Cameras that are not ROS: anything OpenCV's VideoCapture opens — a camera index (``0``), a
V4L2 device (``/dev/video0``), a video file, a stream URL (``rtsp://…``, ``http://…``).

A thread reads frames as the camera gives them (a file: at its own frame rate, as a camera
would) and hands each on at once, the consumer taking the latest (``on_frame``); nothing
queues behind a slow consumer. A device that cannot be opened, that gives frames of another
size than its calibration, or that stops delivering (no frame for ``STALL_S``, the end of a
file) is a ``DeviceError``: a ``ConfigError``, since no restart makes the camera work, so
the supervisor stops the stack — and the robot holds still — rather than reopen the device
in a loop.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from vservo.shared.config import ConfigError

STALL_S = 2.0  # no frame for this long: the camera stopped delivering
FILE_FPS = 30.0  # a video file that does not say its frame rate is played at this one
OPEN_FRAMES = 3  # frames read at the start: a camera's first are often dark or half-set


class DeviceError(ConfigError):
    """A camera device that cannot be used as configured."""


@dataclass(frozen=True)
class Frame:
    """One frame: (H, W, 3) uint8 RGB ``pixels``, its ``index`` from 0 and ``stamp`` (s
    since the epoch, when it was read)."""

    index: int
    stamp: float
    pixels: np.ndarray


def _source(device: str) -> int | str:
    """An index for a number, else the device path, file or URL as it is."""
    return int(device) if device.strip().isdigit() else device


def _is_file(device: str) -> bool:
    return Path(device).is_file()


class VideoSource:
    """``device`` read on a thread of its own, each frame given to ``on_frame`` as it comes;
    ``width`` × ``height``: the size its calibration is for (a live camera is asked for it).
    Use as a context manager; ``error`` says why it stopped, once it has."""

    def __init__(
        self, device: str, width: int, height: int, on_frame: Callable[[Frame], None]
    ) -> None:
        self.device, self.width, self.height = device, width, height
        self._on_frame = on_frame
        self.file = _is_file(device)
        self.error: str | None = None
        self.last_frame_at = time.monotonic()
        self._stop = threading.Event()
        self._capture = cv2.VideoCapture(_source(device))
        if not self._capture.isOpened():
            self._capture.release()
            what = "no such file or device" if not self.file else "OpenCV cannot decode it"
            raise DeviceError(f"camera.device {device!r} cannot be opened ({what})")
        if not self.file:
            self._capture.set(cv2.CAP_PROP_FRAME_WIDTH, width)
            self._capture.set(cv2.CAP_PROP_FRAME_HEIGHT, height)
        fps = self._capture.get(cv2.CAP_PROP_FPS) if self.file else 0.0
        self.period_s = 1.0 / fps if fps and fps > 0 else (1.0 / FILE_FPS if self.file else 0.0)
        first = self._read()
        if first is None:
            self.close()
            raise DeviceError(f"camera.device {device!r} opened but gave no frame")
        if first.shape[:2] != (height, width):
            self.close()
            raise DeviceError(
                f"camera.device {device!r} gives {first.shape[1]}×{first.shape[0]} frames; the "
                f"camera's calibration is for {width}×{height} (camera.calibration, or "
                "camera.width and camera.height)"
            )
        self._thread = threading.Thread(target=self._run, args=(first,), name="video", daemon=True)
        self._thread.start()

    def _read(self) -> np.ndarray | None:
        ok, bgr = self._capture.read()
        if not ok or bgr is None or bgr.ndim != 3 or bgr.shape[2] != 3:
            return None
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def _run(self, first: np.ndarray) -> None:
        index, due = 0, time.monotonic()
        pixels: np.ndarray | None = first
        while not self._stop.is_set():
            if pixels is None:
                self.error = (
                    f"camera.device {self.device!r}: the video file ended"
                    if self.file
                    else f"camera.device {self.device!r} stopped delivering frames"
                )
                return
            if index >= OPEN_FRAMES or self.file:
                self.last_frame_at = time.monotonic()
                self._on_frame(Frame(index, time.time(), pixels))
            index += 1
            if self.period_s:  # a file plays at its frame rate; a camera's read waits
                due += self.period_s
                if self._stop.wait(max(0.0, due - time.monotonic())):
                    return
            pixels = self._read()

    def stalled_s(self) -> float:
        """How long since the last frame (s)."""
        return time.monotonic() - self.last_frame_at

    def check(self) -> None:
        """Raise ``DeviceError`` once the camera stopped delivering (its end, or no frame for
        ``STALL_S``)."""
        if self.error is not None:
            raise DeviceError(self.error)
        if self.stalled_s() > STALL_S:
            raise DeviceError(
                f"camera.device {self.device!r} gave no frame for {self.stalled_s():.1f} s"
            )

    def close(self) -> None:
        self._stop.set()
        thread = getattr(self, "_thread", None)
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        self._capture.release()

    def __enter__(self) -> VideoSource:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
