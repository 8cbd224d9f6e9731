"""Recorder: every message of the robot's namespace into a rerun recording
(``shared.recording``), flushed at least every ``FLUSH_S`` so that a killed recorder loses at
most its last second, in segments of ``SEGMENT_S``; camera images are left out while the disk
is low (``DiskGuard``)."""

from __future__ import annotations

import argparse
import time
import uuid
from pathlib import Path

from vservo.shared.messages import Image, Message
from vservo.shared.recording import DiskGuard, SegmentedRecording
from vservo.shared.runtime import Service, service_main
from vservo.shared.vision.features import Detector

FLUSH_S = 1.0
SEGMENT_S = 60.0
INBOX_BYTES = 64 * 1024 * 1024  # ~70 raw 640×480 frames; beyond, the oldest are dropped


def _arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--output", required=True, help="the .rrd file to write")
    parser.add_argument("--recording-id", default=None, help="rerun recording id (default: new)")
    parser.add_argument("--viewer", default=None, metavar="URL", help="also stream to a viewer")


def loop(svc: Service) -> None:
    sc, keys = svc.require_scenario(), svc.bus.keys
    output = Path(svc.args.output)
    output.parent.mkdir(parents=True, exist_ok=True)
    rec_id = svc.args.recording_id or str(uuid.uuid4())
    rec = SegmentedRecording(output, rec_id, sc, segment_s=SEGMENT_S, viewer_url=svc.args.viewer)
    guard = DiskGuard(output.parent, sc.recording.min_free_mb)
    detector = Detector.of(sc.features)

    def check_disk() -> None:
        if (line := guard.check()) is not None:
            svc.log.warning("%s", line)
        svc.notes.pop("disk", None)
        svc.notes.update({"disk": guard.note} if guard.note else {})

    def record(msg: Message) -> None:
        if guard.keep(msg):
            rec.log(msg)
            svc.counters["recorded"] += 1
            if rec.completed > svc.seq:  # a run's end waits for its last frame to be recorded
                svc.seq = rec.completed
                svc.report()
        if guard.skipped:
            svc.counters["images_skipped"] = guard.skipped

    def log_reference(ref: Image | None) -> None:
        if ref is not None and not rec.has_reference:
            rec.log_reference(ref, detector.detect_and_describe(ref.pixels).xy)

    check_disk()
    svc.log.info("recording to %s", rec.path)
    inbox = svc.inbox(depth=512, max_bytes=INBOX_BYTES)
    svc.ready()
    # The reference is fetched off the loop: a restarted recorder must drain its inbox at once.
    reference = svc.fetch_later(keys.reference, Image.decode, "reference")
    flush_at = time.monotonic() + FLUSH_S

    def until_flush() -> float:
        return flush_at - time.monotonic()

    try:
        for msg in svc.each(inbox, until_flush):
            log_reference(reference.result() if reference.done() else None)
            if msg is not None:
                record(msg)
            if until_flush() <= 0:
                if rec.flush():
                    svc.log.info("recording to %s", rec.path)
                flush_at = time.monotonic() + FLUSH_S
                check_disk()
        for msg in inbox.drain():  # whatever arrived before the stop
            record(msg)
        log_reference(reference.result() if reference.done() else None)
        if not rec.has_reference:  # a short run may end first: one last try
            log_reference(svc.ask(keys.reference, Image.decode, "reference"))
    finally:
        rec.close()
        svc.counters["overflow"] = sum(inbox.overflow.values())


if __name__ == "__main__":
    service_main("recorder", loop, _arguments)
