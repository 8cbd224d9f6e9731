"""Numbers a command saves for later: its ``--json`` file."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any


def write_json(path: str | None, data: Any, *, say: bool = True) -> None:
    """Save numbers at ``--json PATH`` (if given), and say where unless ``say`` is false."""
    if path:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        Path(path).write_text(json.dumps(data, indent=2) + "\n", encoding="utf-8")
        if say:
            print(f"\nwrote {path}")
