"""The simulated robot's state kept in a file, so that it survives a restart of the
simulator: ``{"seq": tick, "pose": [...]}`` in msgpack, written atomically — the robot's
``state``: a planar robot's pose (x_m, z_m, theta_rad), an arm's joint positions (rad)."""

from __future__ import annotations

import os
from pathlib import Path

import msgpack
import numpy as np


def load_state(path: Path | None) -> tuple[int, np.ndarray] | None:
    """(tick, state) from ``path``, or None when there is no file (yet)."""
    if path is None or not path.exists():
        return None
    data = msgpack.unpackb(path.read_bytes())
    return int(data["seq"]), np.array(data["pose"], dtype=np.float64)


def save_state(path: Path | None, seq: int, pose: np.ndarray) -> None:
    """Write (tick, pose) to ``path`` through a temporary file and a rename."""
    if path is None:
        return
    tmp = path.with_suffix(".tmp")
    tmp.write_bytes(msgpack.packb({"seq": seq, "pose": [float(v) for v in pose]}))
    os.replace(tmp, path)


class Ticks:
    """The robot's tick ``seq`` and the twist applied in the last one (``applied``), kept in
    ``path`` (if given) after every tick, so that a restarted simulator resumes there."""

    def __init__(self, path: Path | None) -> None:
        self.path = path
        resumed = load_state(path)
        self.resumed = resumed is not None
        self.seq = resumed[0] if resumed else 0
        self.resumed_state: np.ndarray | None = resumed[1] if resumed else None
        self.applied = np.zeros(0)

    def start(self, state: np.ndarray, twist_size: int) -> None:
        """The robot is at ``state`` (its start, or the resumed one); saved."""
        self.applied = np.zeros(twist_size)
        save_state(self.path, self.seq, state)

    def advance(self, twist: np.ndarray, state_after: np.ndarray) -> None:
        """One tick done with ``twist``, ending at ``state_after``; saved."""
        self.applied = twist
        self.seq += 1
        save_state(self.path, self.seq, state_after)
