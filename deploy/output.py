"""Files a command saves for later: its ``--json`` file, a campaign's per-trial results.
Every one is written atomically (a temporary file beside it, then renamed over it), so that a
command killed at any moment leaves either the old file or the new one, never half of one."""

from __future__ import annotations

import json
import os
import sys
import tempfile
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from vservo.deploy.results import to_json
from vservo.shared.geometry.lens import Lens


def write_atomic(path: str | Path, data: bytes) -> None:
    """``data`` at ``path`` in one step: written to a temporary file in the same folder,
    flushed to disk, then renamed over ``path`` (``os.replace`` is atomic on one file
    system)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
        os.chmod(tmp, 0o644)  # as an ordinary file, not mkstemp's private 0600
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def write_json(path: str | Path | None, data: Any, *, say: bool = True) -> None:
    """Save results at ``--json PATH`` (if given; through ``to_json``), and say where unless
    ``say`` is false."""
    if path:
        write_atomic(path, (json.dumps(to_json(data), indent=2) + "\n").encode())
        if say:
            print(f"\nwrote {path}")


def camera_section(lens: Lens, source: str) -> str:
    """A ``[camera]`` section of ``lens`` for a scenario file, saying where it came from."""
    K = lens.K
    d = ", ".join(f"{c:.8g}" for c in lens.coefficients) if lens.distorted else ""
    return "\n".join(
        [
            f"[camera]  # {source}",
            f"width = {lens.width}",
            f"height = {lens.height}",
            f"fx = {K[0, 0]:.3f}",
            f"fy = {K[1, 1]:.3f}",
            f"cx = {K[0, 2]:.3f}",
            f"cy = {K[1, 2]:.3f}",
            f'distortion_model = "{lens.model}"',
            f"distortion = [{d}]",
        ]
    )


def save_goal_image(
    command: str, out: str, pixels: np.ndarray, lens: Lens | None, source: str
) -> int:
    """Write a goal image (RGB (H, W, 3)) at ``out`` and print the ``[camera]`` section it goes
    with; the exit code of ``vservo <command>``."""
    if not cv2.imwrite(out, cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR)):
        print(f"vservo {command}: cannot write {out}", file=sys.stderr)
        return 1
    print(f"wrote {out} ({pixels.shape[1]}×{pixels.shape[0]}) from {source}")
    if lens is not None:
        print(camera_section(lens, source))
    return 0
