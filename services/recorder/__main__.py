"""Recorder: subscribe to the robot's namespace and log every message into a rerun recording,
flushed at least every second so that a killed recorder loses at most its last second.
A recorder restarted on an existing file writes the next segment (``<name>.part<N>.rrd``)
with the same recording id instead of overwriting it; a long run is split into segments of
``SEGMENT_S`` the same way (the rerun stream holds memory until it is closed). Readers,
the viewer, replay and report take the segments as one run."""

from __future__ import annotations

import argparse
import shutil
import threading
import time
import uuid
from pathlib import Path

import numpy as np

from shared.bus import Inbox
from shared.messages import (
    Command,
    Image,
    Matches,
    Message,
    ServoError,
    State,
    Status,
)
from shared.recording import RunRecording
from shared.runtime import POLL_S, Service, service_main
from shared.vision.features import Detector

FLUSH_S = 1.0
SEGMENT_S = 60.0  # a long run is written as one-minute segments <name>.rrd, <name>.part1.rrd, …
# What a recorder that falls behind may hold: about 70 raw 640×480 frames with their messages.
# Beyond it the oldest are dropped and counted (inbox_dropped in vservo status).
INBOX_BYTES = 64 * 1024 * 1024


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--output", required=True, help="the .rrd file to write")
    parser.add_argument("--recording-id", default=None, help="rerun recording id (default: new)")
    parser.add_argument(
        "--viewer",
        default=None,
        metavar="URL",
        help="also stream to a rerun viewer (rerun+http://127.0.0.1:9876/proxy)",
    )


def segment_path(path: Path) -> Path:
    """``path`` if free, else the first free ``<stem>.part<N>.rrd`` beside it."""
    if not path.exists():
        return path
    n = 1
    while (candidate := path.with_name(f"{path.stem}.part{n}{path.suffix}")).exists():
        n += 1
    return candidate


def _with_features(svc: Service, ref: Image | None) -> tuple[Image, np.ndarray] | None:
    """The reference image with its features as the features service computes them."""
    if ref is None:
        return None
    sc = svc.require_scenario()
    features = Detector(sc.features.detector, sc.features.max_features)
    return ref, features.detect_and_describe(ref.pixels).xy


class _Reference(threading.Thread):
    """Fetches the reference off the recording loop: a restarted recorder must drain its
    inbox at once, not after computing features."""

    def __init__(self, svc: Service) -> None:
        super().__init__(name="reference", daemon=True)
        self.svc = svc
        self.result: tuple[Image, np.ndarray] | None = None

    def run(self) -> None:
        ref = self.svc.fetch(self.svc.bus.keys.reference, Image.decode, "reference")
        self.result = _with_features(self.svc, ref)


class DiskGuard:
    """Stops storing camera images while the recording's disk has less than ``min_free_mb``
    free, and stores them again above twice that; the rest of the run (scalars, matches,
    commands) is still recorded. Says so in the log and in the status (``notes["disk"]``,
    ``counters["images_skipped"]``)."""

    def __init__(self, svc: Service, folder: Path, min_free_mb: float) -> None:
        self.svc, self.folder, self.min_free_mb = svc, folder, min_free_mb
        self.images = True

    def check(self) -> None:
        try:
            free_mb = shutil.disk_usage(self.folder).free / 1e6
        except OSError as exc:  # the folder went away: nothing to decide on
            self.svc.log.warning("cannot read the free space of %s: %s", self.folder, exc)
            return
        if self.images and free_mb < self.min_free_mb:
            self.images = False
            note = f"low: {free_mb:.0f} MB free on {self.folder}, camera images not recorded"
            self.svc.notes["disk"] = note
            self.svc.log.warning(
                "disk %s (below recording.min_free_mb = %.0f); scalars still are",
                note,
                self.min_free_mb,
            )
        elif not self.images and free_mb > 2 * self.min_free_mb:
            self.images = True
            self.svc.notes.pop("disk", None)
            self.svc.log.info("disk has %.0f MB free again: recording camera images", free_mb)

    def keep(self, msg: object) -> bool:
        """Whether to record ``msg`` now (not a camera image while the disk is low)."""
        if self.images or not isinstance(msg, Image):
            return True
        self.svc.counters["images_skipped"] += 1
        return False


def loop(svc: Service) -> None:
    sc = svc.require_scenario()
    keys = svc.bus.keys
    output = Path(svc.args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    recording_id = svc.args.recording_id or str(uuid.uuid4())

    def open_segment() -> RunRecording:
        path = segment_path(output)
        svc.log.info("recording to %s", path)
        return RunRecording(path, recording_id, sc, viewer_url=svc.args.viewer)

    recording = open_segment()
    guard = DiskGuard(svc, output.parent, sc.recording.min_free_mb)
    guard.check()
    segment_started = time.monotonic()
    inbox: Inbox[Message] = svc.bus.subscribe(
        {
            keys.state: State,
            keys.image: Image,
            keys.matches: Matches,
            keys.servo_error: ServoError,
            keys.command: Command,
            keys.status_all: Status,
        },
        depth=512,
        max_bytes=INBOX_BYTES,
    )
    svc.ready()
    reference = _Reference(svc)
    reference.start()
    logged_reference = False
    last_flush = time.monotonic()
    try:
        while not svc.stopping:
            if not logged_reference and reference.result is not None:
                recording.log_reference(*reference.result)
                logged_reference = True
            msg = inbox.get(timeout=POLL_S)
            if msg is not None and guard.keep(msg):
                recording.log(msg)
                svc.counters["recorded"] += 1
                svc.seq = max(recording.last_seq, 0)  # -1 until a frame: not a valid seq
            if time.monotonic() - last_flush >= FLUSH_S:
                recording.flush()
                last_flush = time.monotonic()
                guard.check()
            if time.monotonic() - segment_started >= SEGMENT_S:
                # The rerun stream keeps growing in memory until it is closed: a new
                # segment (same recording id) every SEGMENT_S bounds the recorder's RSS.
                recording.close()
                recording = open_segment()
                segment_started = time.monotonic()
                if logged_reference and reference.result is not None:
                    recording.log_reference(*reference.result)
        for msg in inbox.drain():  # whatever arrived before the stop
            if guard.keep(msg):
                recording.log(msg)
                svc.counters["recorded"] += 1
        if not logged_reference:  # a short run may end first: one last try
            result = reference.result or _with_features(
                svc, svc.ask(keys.reference, Image.decode, "reference")
            )
            if result is not None:
                recording.log_reference(*result)
    finally:
        recording.close()
        svc.counters["overflow"] = sum(inbox.overflow.values())


if __name__ == "__main__":
    service_main("recorder", loop, _arguments)
