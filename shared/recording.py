"""Logging a run into a rerun recording: entity paths, timelines and what goes where.

Timelines: ``frame`` (sequence: the simulator tick of the message) and ``sim_time``
(duration: the tick's simulated time). Both come from the message, never from arrival time.

Entity tree:
    reference/image                   desired view (static)
    camera/image                      current image;  camera/image/keypoints, …/inliers
    servo/error_norm, servo/mean_px, servo/n_features
    command/<component>               velocity command components
    pose_error/x_m, …/z_m, …/theta_rad  true pose error from the simulator
    timing/<stage>_ms                 per-stage wall time
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import rerun as rr

from shared.messages import Command, Image, Matches, Message, ServoError, State

COMMAND_NAMES = {"planar3": ("vx_mps", "vz_mps", "wy_rps"), "unicycle": ("v_mps", "w_rps")}
INLIER_COLOUR = (40, 220, 60)
OUTLIER_COLOUR = (230, 40, 40)


class RunRecording:
    """One rerun recording stream saved to ``path``; ``log(msg)`` for every bus message."""

    def __init__(self, path: Path, recording_id: str, scenario_name: str) -> None:
        self.path = path
        self.stream = rr.RecordingStream("vservo", recording_id=recording_id)
        self.stream.save(str(path))
        self.stream.log("scenario", rr.TextDocument(scenario_name), static=True)
        self.last_seq = -1

    def _at(self, msg: Message) -> None:
        self.stream.set_time("frame", sequence=msg.seq)
        self.stream.set_time("sim_time", duration=msg.stamp)
        self.last_seq = max(self.last_seq, msg.seq)

    def log_reference(self, image: Image) -> None:
        self.stream.log("reference/image", rr.Image(image.pixels), static=True)

    def log(self, msg: Message) -> None:
        self._at(msg)
        rec = self.stream
        if isinstance(msg, State):
            for name, value in zip(("x_m", "z_m", "theta_rad"), msg.pose, strict=True):
                rec.log(f"pose_error/{name}", rr.Scalars(float(value)))
        elif isinstance(msg, Image):
            rec.log("camera/image", rr.Image(msg.pixels))
        elif isinstance(msg, Matches):
            rec.log("camera/image/keypoints", rr.Points2D(msg.keypoints_xy, radii=1.5))
            inl = msg.inlier
            rec.log(
                "camera/image/inliers",
                rr.Points2D(msg.current_xy[inl], colors=INLIER_COLOUR, radii=3.0),
            )
            rec.log(
                "camera/image/outliers",
                rr.Points2D(msg.current_xy[~inl], colors=OUTLIER_COLOUR, radii=3.0),
            )
            for stage, ms in msg.timings_ms.items():
                rec.log(f"timing/{stage}_ms", rr.Scalars(ms))
            rec.log("servo/n_inliers", rr.Scalars(float(np.count_nonzero(inl))))
        elif isinstance(msg, ServoError):
            rec.log("servo/error_norm", rr.Scalars(msg.error_norm))
            rec.log("servo/mean_px", rr.Scalars(msg.mean_px))
            rec.log("servo/n_features", rr.Scalars(float(msg.n_features)))
            rec.log("timing/control_ms", rr.Scalars(msg.control_ms))
        elif isinstance(msg, Command):
            for name, value in zip(COMMAND_NAMES[msg.model], msg.values, strict=True):
                rec.log(f"command/{name}", rr.Scalars(float(value)))

    def flush(self) -> None:
        self.stream.flush(timeout_sec=5.0)

    def close(self) -> None:
        self.stream.flush(timeout_sec=10.0)
        self.stream.disconnect()
