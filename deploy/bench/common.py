"""What every bench shares: the machine it ran on, its JSON output, a network of its own for
each run, arrival stamps, percentiles and the median time of a call."""

from __future__ import annotations

import os
import platform
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from vservo.shared.bus import Bus
from vservo.shared.messages import Message


def machine_info() -> dict[str, Any]:
    """What the numbers were measured on."""
    cpu = "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "platform": platform.platform(),
    }


def stamp_arrivals(bus: Bus, key: str, cls: type[Message], arrivals: dict[int, float]) -> None:
    """Record in ``arrivals`` when each message of ``key`` first reaches this process
    (perf_counter, as Zenoh hands over the sample, before it is decoded), so that what is
    measured is the system's latency and not the measuring process's own decoding and
    thread hand-overs. Zenoh's thread adds to
    ``arrivals`` meanwhile: copy its keys (``list(…)``) before iterating. The inbox keeps
    only the latest message: nothing reads it."""

    def decode(_key: str, payload: bytes, _attachment: bytes | None) -> Message:
        now = time.perf_counter()
        msg = cls.decode(payload)
        arrivals.setdefault(msg.seq, now)
        return msg

    bus.subscribe_raw({key: decode}, depth=1)


def percentiles(values: list[float]) -> dict[str, float | None]:
    """Median, 90th and 99th percentile of ``values`` and their count (None when empty)."""
    if not values:
        return {"median": None, "p90": None, "p99": None, "n": 0}
    a = np.asarray(values)
    return {
        "median": float(np.median(a)),
        "p90": float(np.percentile(a, 90)),
        "p99": float(np.percentile(a, 99)),
        "n": len(values),
    }


def median_ms(fn: Callable[[], Any], repeats: int) -> float:
    """The median wall time (ms) of ``repeats`` calls of ``fn`` (perf_counter)."""
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)) * 1e3


def fmt(v: Any, spec: str) -> str:
    """A table cell: ``v`` formatted, or a dash for a value not measured (None, NaN)."""
    if v is None or (isinstance(v, float) and v != v):
        return "–"
    return format(v, spec)
