"""The recorder's policy for a filling disk: below ``recording.min_free_mb`` free, camera
images are left out of the recording (they are most of its bytes) while everything else a run
did (scalars, matches, commands) is still written; above twice that, images are recorded
again."""

from __future__ import annotations

import shutil
from pathlib import Path

from vservo.shared.messages import Image, Message


class DiskGuard:
    """Whether camera images are stored, from the free space of ``folder`` (MB, asked at each
    ``check``). ``check`` returns a line for the log when that changes; ``note`` is the
    condition while images are left out, ``skipped`` how many were."""

    def __init__(self, folder: Path, min_free_mb: float) -> None:
        self.folder, self.min_free_mb = folder, min_free_mb
        self.images = True
        self.skipped = 0
        self.note: str | None = None

    def check(self) -> str | None:
        try:
            free_mb = shutil.disk_usage(self.folder).free / 1e6
        except OSError as exc:  # the folder went away: nothing to decide on
            return f"cannot read the free space of {self.folder}: {exc}"
        if self.images and free_mb < self.min_free_mb:
            self.images = False
            self.note = f"low: {free_mb:.0f} MB free on {self.folder}, camera images not recorded"
            return (
                f"disk {self.note} (below recording.min_free_mb = {self.min_free_mb:.0f}); "
                "scalars still are"
            )
        if not self.images and free_mb > 2 * self.min_free_mb:
            self.images, self.note = True, None
            return f"disk has {free_mb:.0f} MB free again: recording camera images"
        return None

    def keep(self, msg: Message) -> bool:
        """Whether to record ``msg`` now (not a camera image while the disk is low)."""
        if self.images or not isinstance(msg, Image):
            return True
        self.skipped += 1
        return False
