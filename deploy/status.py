"""``vservo status``: ask the running supervisors for their tables over Zenoh."""

from __future__ import annotations

from typing import Any

import msgpack

from vservo.deploy.supervisor import SupervisorError, profile_files
from vservo.shared.bus import Bus, BusConfig, BusError


def query_status(
    robot: str, endpoint: str, timeout: float = 3.0, profile: str | None = None
) -> dict[str, Any] | None:
    """Ask the running supervisors for their tables over Zenoh (several when the stack is
    spread over hosts: their rows are merged); None if none answered."""
    _, service_file = profile_files(profile)
    conf = BusConfig(robot=robot, connect=(endpoint,), config_file=service_file)
    try:
        with Bus(conf) as bus:
            payloads = bus.query_all(bus.keys.supervisor, timeout=timeout)
    except BusError:  # nothing listens there: no supervisor to answer
        return None
    if not payloads:
        return None
    merged: dict[str, Any] | None = None
    for payload in payloads:
        try:
            answer = msgpack.unpackb(payload, raw=False)
        except Exception as exc:  # msgpack raises several unrelated types
            raise SupervisorError(f"the status answer is not msgpack ({exc})") from None
        if not isinstance(answer, dict) or not isinstance(answer.get("services"), list):
            raise SupervisorError("the status answer is not a supervisor's table")
        if merged is None:
            merged = answer
        else:
            merged["services"] = merged["services"] + answer["services"]
            merged["failure"] = merged.get("failure") or answer.get("failure")
    return merged
