"""A run in a rerun recording: the entity names (``entities``), writing (``writer``), the
recorder's low-disk policy (``disk``), reading back (``reader``) and salvage of a file cut
short (``salvage``). Only this package imports
rerun. The names are re-exported here."""

from vservo.shared.recording.disk import DiskGuard
from vservo.shared.recording.entities import COMMAND_NAMES, POSE_NAMES, TWIST_NAMES
from vservo.shared.recording.reader import (
    RecordedRun,
    RecordingError,
    read_run,
    rrd_version,
    segments,
)
from vservo.shared.recording.writer import (
    RunRecording,
    SegmentedRecording,
    blueprint,
    segment_path,
)

__all__ = [
    "COMMAND_NAMES",
    "POSE_NAMES",
    "TWIST_NAMES",
    "DiskGuard",
    "RecordedRun",
    "RecordingError",
    "RunRecording",
    "SegmentedRecording",
    "blueprint",
    "read_run",
    "rrd_version",
    "segment_path",
    "segments",
]
