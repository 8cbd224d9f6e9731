"""Recorder: subscribe to the robot's namespace and log every message into a rerun recording,
flushed at least every second so that a killed recorder loses at most its last second.
A recorder restarted on an existing file writes the next segment (``<name>.part<N>.rrd``)
with the same recording id instead of overwriting it."""

from __future__ import annotations

import argparse
import time
import uuid
from pathlib import Path

from shared.messages import Command, Image, Matches, ServoError, State
from shared.recording import RunRecording
from shared.runtime import POLL_S, Service, service_main

FLUSH_S = 1.0


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--output", required=True, help="the .rrd file to write")
    parser.add_argument("--recording-id", default=None, help="rerun recording id (default: new)")


def segment_path(path: Path) -> Path:
    """``path`` if free, else the first free ``<stem>.part<N>.rrd`` beside it."""
    if not path.exists():
        return path
    n = 1
    while (candidate := path.with_name(f"{path.stem}.part{n}{path.suffix}")).exists():
        n += 1
    return candidate


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    keys = svc.bus.keys
    path = segment_path(Path(svc.args.output))
    path.parent.mkdir(parents=True, exist_ok=True)
    recording = RunRecording(path, svc.args.recording_id or str(uuid.uuid4()), sc.name)
    svc.log.info("recording to %s", path)
    inbox = svc.bus.subscribe(
        {
            keys.state: State,
            keys.image: Image,
            keys.matches: Matches,
            keys.servo_error: ServoError,
            keys.command: Command,
        },
        depth=512,
    )
    svc.ready()
    reference = svc.bus.query(keys.reference, timeout=5.0)
    if reference is not None:
        recording.log_reference(Image.decode(reference))
    last_flush = time.monotonic()
    try:
        while not svc.stopping:
            msg = inbox.get(timeout=POLL_S)
            if msg is not None:
                recording.log(msg)
                svc.counters["recorded"] += 1
                svc.seq = recording.last_seq
            if time.monotonic() - last_flush >= FLUSH_S:
                recording.flush()
                last_flush = time.monotonic()
        for msg in inbox.drain():  # whatever arrived before the stop
            recording.log(msg)
            svc.counters["recorded"] += 1
    finally:
        recording.close()
        svc.counters["overflow"] = sum(inbox.overflow.values())


if __name__ == "__main__":
    service_main("recorder", loop, _arguments)
