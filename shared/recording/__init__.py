"""A run in a rerun recording: the entity names (``entities``), writing (``writer``), reading
back (``reader``) and salvage of a file cut short (``salvage``). Only this package imports
rerun. The names are re-exported here."""

from shared.recording.entities import COMMAND_NAMES, POSE_NAMES, TWIST_NAMES
from shared.recording.reader import (
    RecordedRun,
    RecordingError,
    read_run,
    rrd_version,
    segments,
)
from shared.recording.writer import (
    DiskGuard,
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
