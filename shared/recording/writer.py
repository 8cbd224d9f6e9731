"""Writing a run into a rerun recording: what goes where (``shared.recording.entities``), the
default viewer layout built from those names, and one-minute segments."""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from vservo.shared.config import Scenario, to_toml
from vservo.shared.geometry.camera import project, target_corners
from vservo.shared.geometry.homography import transfer
from vservo.shared.geometry.lens import Lens, lens_of
from vservo.shared.messages import (
    Command,
    Image,
    Matches,
    Message,
    PreflightReport,
    ServoError,
    State,
    Status,
)
from vservo.shared.recording import entities as E

INLIER_COLOUR = (40, 220, 60)
OUTLIER_COLOUR = (230, 40, 40)
TARGET_COLOUR = (255, 200, 0)
ARM_COLOUR = (200, 200, 210)
GAP_PX = 16  # between the reference and the current image in the composite view


def vservo_version() -> str:
    """The installed vservo's version (``unknown`` when run from a tree never installed)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("vservo")
    except PackageNotFoundError:
        return "unknown"


HEADING_M = 0.08  # length of a heading arrow in the top-down view
EDGE_POINTS = 16  # an outline drawn over a distorted image bends: points per edge
EVERY_FRAME_SO_FAR = rrb.VisibleTimeRange(
    E.FRAME,
    start=rrb.TimeRangeBoundary.infinite(),
    end=rrb.TimeRangeBoundary.cursor_relative(),
)


def blueprint() -> rrb.Blueprint:
    """The default layout: the camera and the matches composite on the left, the path seen
    from above and the cameras in 3D in the middle, the curves on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="camera", origin=f"/{E.CAMERA}"),
                rrb.Spatial2DView(
                    name="matches",
                    origin="/",
                    contents=[E.subtree(r) for r in (E.REFERENCE_ROOT, E.CAMERA, E.MATCH_LINES)],
                ),
            ),
            rrb.Vertical(
                rrb.Spatial2DView(
                    name="path (top-down, m)", origin=f"/{E.TOP}", time_ranges=EVERY_FRAME_SO_FAR
                ),
                rrb.Spatial3DView(name="cameras, arm and target", origin=f"/{E.WORLD}"),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(
                    name="feature error",
                    origin=f"/{E.SERVO}",
                    contents=[f"/{E.MEAN_PX}", f"/{E.ERROR_NORM}"],
                ),
                rrb.TimeSeriesView(name="velocities", origin=f"/{E.COMMAND}"),
                rrb.TimeSeriesView(name="pose error", origin=f"/{E.POSE}"),
                rrb.TimeSeriesView(name="timings (ms)", origin=f"/{E.TIMING}"),
                rrb.TimeSeriesView(name="estimator", origin=f"/{E.ESTIMATOR}"),
            ),
            column_shares=[3, 2, 2],
        ),
        rrb.TimePanel(state="collapsed"),
    )


def _png(pixels: np.ndarray) -> Any:
    """(H, W, 3) uint8 RGB as a lossless PNG image of the recording."""
    ok, buf = cv2.imencode(".png", cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR))
    if not ok:
        raise RuntimeError("PNG encoding failed")
    return rr.EncodedImage(contents=buf.tobytes(), media_type="image/png")


class RunRecording:
    """One rerun recording stream saved to ``path`` (and streamed to a viewer at
    ``viewer_url`` if given); ``log(msg)`` for every bus message."""

    def __init__(
        self,
        path: Path,
        recording_id: str,
        scenario: Scenario,
        viewer_url: str | None = None,
    ) -> None:
        self.path = path
        self.scenario = scenario
        self.stream = rr.RecordingStream("vservo", recording_id=recording_id)
        sinks: list[Any] = [rr.FileSink(str(path))]
        if viewer_url:
            sinks.append(rr.GrpcSink(viewer_url))
        self.stream.set_sinks(*sinks, default_blueprint=blueprint())
        self.stream.log(
            E.SCENARIO, rr.TextDocument(to_toml(scenario), media_type="text/plain"), static=True
        )
        self.stream.log(
            E.RECORDING_META,
            rr.AnyValues(
                format=E.FORMAT,
                vservo=vservo_version(),
                mode=scenario.run.mode,
                images=scenario.recording.image_format(scenario.run.mode),
                bus_encoding=scenario.camera.encoding,
            ),
            static=True,
        )
        self.lens = Lens.of_config(scenario.camera)
        self._log_camera_meta()
        self._log_world()
        self.last_seq = -1
        self._status: dict[str, tuple[str, int]] = {}
        # What each kind of bus message becomes in the recording; other kinds are not recorded.
        self._writers: dict[type, Callable[[Any], None]] = {
            State: self._at_frame(self._log_state),
            Image: self._at_frame(self._log_image),
            Matches: self._at_frame(self._log_matches),
            ServoError: self._at_frame(self._log_servo_error),
            Command: self._at_frame(self._log_command),
            PreflightReport: self._at_frame(self._log_preflight),
            Status: self._log_status,  # at the latest frame: a status has none of its own
        }

    def _log_camera_meta(self) -> None:
        """The camera (static): its intrinsics and lens, where the composite view puts the
        current image, and the outline of the target in the desired image."""
        lens, rec = self.lens, self.stream
        K = lens.K
        meta = rr.AnyValues(
            fx=K[0, 0],
            fy=K[1, 1],
            cx=K[0, 2],
            cy=K[1, 2],
            width=lens.width,
            height=lens.height,
            distortion_model=lens.model,
            distortion=list(lens.coefficients),
        )
        rec.log(E.CAMERA_META, meta, static=True)
        rec.log(E.CAMERA, rr.Transform3D(translation=[lens.width + GAP_PX, 0.0, 0.0]), static=True)
        self.target_ref = project(target_corners(self.scenario.target), K)  # (4, 2) ideal px
        for path in (E.WORLD_GOAL, E.WORLD_CAMERA):
            rec.log(
                path,
                rr.Pinhole(
                    image_from_camera=K,
                    resolution=[lens.width, lens.height],
                    image_plane_distance=0.2,
                ),
                static=True,
            )

    def set_lens(self, lens: Lens) -> None:
        """The camera the images come from, when it is not ``[camera]``'s (intrinsics from a
        ROS 2 camera_info): logged again, and drawn over from now on."""
        if lens != self.lens:
            self.lens = lens
            self._log_camera_meta()

    def _raw(self, ideal: np.ndarray) -> np.ndarray:
        """Ideal pixels (N, 2) as drawn over the camera's (distorted) images."""
        if not self.lens.distorted or len(ideal) == 0:
            return np.asarray(ideal, dtype=np.float32)
        return self.lens.distort(ideal).astype(np.float32)

    def _outline(self, corners: np.ndarray) -> np.ndarray:
        """A closed outline through ``corners`` (ideal pixels), as the lens bends it."""
        closed = np.vstack([corners, corners[:1]])
        if not self.lens.distorted:
            return closed
        t = np.linspace(0.0, 1.0, EDGE_POINTS, endpoint=False)[:, None]
        edges = [a + t * (b - a) for a, b in zip(closed[:-1], closed[1:], strict=True)]
        dense = np.vstack([*edges, closed[:1]])
        return self._raw(dense)

    def _log_world(self) -> None:
        """The static parts of the top-down and the 3D view: the target and the goal."""
        rec, sc = self.stream, self.scenario
        corners = target_corners(sc.target)
        half, d = sc.target.width_m / 2, sc.target.distance_m
        rec.log(
            E.TOP_TARGET,
            rr.LineStrips2D([[[-half, -d], [half, -d]]], colors=TARGET_COLOUR, radii=0.01),
            static=True,
        )
        rec.log(
            E.TOP_GOAL,
            rr.Arrows2D(origins=[[0.0, 0.0]], vectors=[[0.0, -HEADING_M]], colors=INLIER_COLOUR),
            static=True,
        )
        rec.log(E.WORLD, rr.ViewCoordinates.RDF, static=True)
        rec.log(
            E.WORLD_TARGET,
            rr.LineStrips3D([np.vstack([corners, corners[:1]])], colors=TARGET_COLOUR),
            static=True,
        )
        rec.log(E.WORLD_GOAL, rr.Transform3D(translation=[0.0, 0.0, 0.0]), static=True)

    def _log_pose(self, pose: np.ndarray) -> None:
        """The camera at ``pose`` (x_m, z_m, theta_rad) in the top-down and the 3D view."""
        x, z, theta = (float(v) for v in pose)
        c, s = float(np.cos(theta)), float(np.sin(theta))
        rec = self.stream
        rec.log(E.TOP_PATH, rr.Points2D([[x, -z]], radii=0.004))
        rec.log(
            E.TOP_HEADING, rr.Arrows2D(origins=[[x, -z]], vectors=[[HEADING_M * s, -HEADING_M * c]])
        )
        # Columns: the camera's axes in the desired camera's frame (a turn θ about y).
        rotation = np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])
        rec.log(E.WORLD_CAMERA, rr.Transform3D(translation=[x, 0.0, z], mat3x3=rotation))

    def _log_camera(self, pose: np.ndarray) -> None:
        """An arm's camera at ``pose`` (6,) (cdMc: t m, θu rad) in the 3D view, and its path
        seen from above (the desired camera's x–z plane, as for planar robots)."""
        t, thetau = pose[:3], pose[3:]
        angle = float(np.linalg.norm(thetau))
        axis = thetau / angle if angle > 0 else np.array([0.0, 0.0, 1.0])
        rotation = rr.RotationAxisAngle(axis=axis, radians=angle)
        rec = self.stream
        rec.log(E.WORLD_CAMERA, rr.Transform3D(translation=t, rotation=rotation))
        rec.log(E.TOP_PATH, rr.Points2D([[float(t[0]), -float(t[2])]], radii=0.004))

    def _set_time(self, msg: Message) -> None:
        self.stream.set_time(E.FRAME, sequence=msg.seq)
        self.stream.set_time(E.SIM_TIME, duration=msg.stamp)
        self.last_seq = max(self.last_seq, msg.seq)

    def _image(self, pixels: np.ndarray) -> Any:
        fmt = self.scenario.recording
        images = fmt.image_format(self.scenario.run.mode)
        if images == "raw":
            return rr.Image(pixels)
        if images == "png":
            return _png(pixels)
        return rr.Image(pixels).compress(jpeg_quality=fmt.jpeg_quality)

    def log_reference(self, image: Image, keypoints_xy: np.ndarray | None = None) -> None:
        """The desired view and its features, once (static). The view is always lossless
        (PNG): a replay serves it to the features service as the reference."""
        rec = self.stream
        rec.log(E.REFERENCE, _png(image.pixels), static=True)
        if keypoints_xy is not None:  # raw pixels: the recorder detects them itself
            rec.log(E.REFERENCE_KEYPOINTS, rr.Points2D(keypoints_xy, radii=1.5), static=True)
        outline = self._outline(self.target_ref)
        rec.log(E.REFERENCE_TARGET, rr.LineStrips2D([outline], colors=TARGET_COLOUR), static=True)

    def log(self, msg: Message) -> None:
        """Record one bus message at its frame (a service's status: at the latest frame)."""
        write = self._writers.get(type(msg))
        if write is not None:
            write(msg)

    def _at_frame(self, write: Callable[[Any], None]) -> Callable[[Any], None]:
        """``write`` of a message logged at its own frame and simulated time."""

        def timed(msg: Any) -> None:
            self._set_time(msg)
            write(msg)

        return timed

    def _log_state(self, msg: State) -> None:
        rec = self.stream
        for name, value in zip(E.pose_names(len(msg.pose)), msg.pose, strict=True):
            rec.log(E.pose(name), rr.Scalars(float(value)))
        for name, value in zip(E.twist_names(len(msg.twist)), msg.twist, strict=True):
            rec.log(E.twist(name), rr.Scalars(float(value)))
        if msg.joints is None or msg.joint_velocities is None:
            self._log_pose(msg.pose)
            return
        for names, values in (
            (E.JOINT_NAMES, msg.joints),
            (E.JOINT_VELOCITY_NAMES, msg.joint_velocities),
        ):
            for name, value in zip(names, values, strict=True):
                rec.log(E.joint(name), rr.Scalars(float(value)))
        self._log_camera(msg.pose)
        if msg.links is not None:
            rec.log(E.WORLD_ARM, rr.LineStrips3D([msg.links], colors=ARM_COLOUR, radii=0.012))

    def _log_image(self, msg: Image) -> None:
        self.set_lens(lens_of(msg))
        if msg.jpeg is not None:  # the bytes that travelled: replay decodes what features did
            image = rr.EncodedImage(contents=msg.jpeg.tobytes(), media_type="image/jpeg")
        else:
            image = self._image(msg.pixels)
        self.stream.log(E.IMAGE, image)
        # the stamp as sent: sim_time holds whole ns, and the law's dt is taken from stamps
        self.stream.log(E.STAMP, rr.Scalars(msg.stamp))

    def _log_servo_error(self, msg: ServoError) -> None:
        rec = self.stream
        rec.log(E.SERVO_ERROR, rr.BarChart(msg.error))
        rec.log(E.ERROR_NORM, rr.Scalars(msg.error_norm))
        rec.log(E.MEAN_PX, rr.Scalars(msg.mean_px))
        rec.log(E.N_FEATURES, rr.Scalars(float(msg.n_features)))
        rec.log(E.GAIN, rr.Scalars(msg.gain))
        rec.log(E.timing("control"), rr.Scalars(msg.control_ms))

    def _log_command(self, msg: Command) -> None:
        for name, value in zip(E.COMMAND_NAMES[msg.model], msg.values, strict=True):
            self.stream.log(E.command(name), rr.Scalars(float(value)))

    def _log_preflight(self, msg: PreflightReport) -> None:
        lines = [f"{axis}: {text}" for axis, text in msg.details.items()]
        verdict = "passed" if msg.passed else f"failed {msg.failure}".rstrip()
        text = "\n".join([f"pre-flight check {verdict}", *lines])
        self.stream.log(E.PREFLIGHT, rr.TextLog(text, level="INFO" if msg.passed else "ERROR"))

    def _log_matches(self, msg: Matches) -> None:
        rec = self.stream
        inl = msg.inlier
        current, desired = self._raw(msg.current_xy), self._raw(msg.desired_xy)
        rec.log(E.KEYPOINTS, rr.Points2D(self._raw(msg.keypoints_xy), radii=1.5))
        rec.log(E.INLIERS, rr.Points2D(current[inl], colors=INLIER_COLOUR, radii=3.0))
        rec.log(E.OUTLIERS, rr.Points2D(current[~inl], colors=OUTLIER_COLOUR, radii=3.0))
        shift = np.array([self.lens.width + GAP_PX, 0.0], np.float32)
        for name, sel, colour in (
            ("inliers", inl, INLIER_COLOUR),
            ("outliers", ~inl, OUTLIER_COLOUR),
        ):
            strips = np.stack([desired[sel], current[sel] + shift], axis=1)
            rec.log(f"{E.MATCH_LINES}/{name}", rr.LineStrips2D(strips, colors=colour, radii=0.5))
        outline = None if msg.homography is None else transfer(msg.homography, self.target_ref)
        if outline is not None and np.all(np.isfinite(outline)):
            rec.log(E.TARGET, rr.LineStrips2D([self._outline(outline)], colors=TARGET_COLOUR))
        else:
            rec.log(E.TARGET, rr.Clear(recursive=False))
        for stage, ms in msg.timings_ms.items():
            rec.log(E.timing(stage), rr.Scalars(ms))
        rec.log(E.N_INLIERS, rr.Scalars(float(np.count_nonzero(inl))))
        for stat, value in msg.estimator_stats.items():
            rec.log(E.estimator(stat), rr.Scalars(float(value)))
        if msg.stop_reason:
            rec.log(E.STOP_REASON, rr.TextLog(msg.stop_reason))

    def _log_status(self, msg: Status) -> None:
        """A line per change of a service's state or pid (a new pid is a restart)."""
        key = (msg.state, msg.pid)
        if self._status.get(msg.service) == key:
            return
        restarted = msg.service in self._status and self._status[msg.service][1] != msg.pid
        self._status[msg.service] = key
        self.stream.set_time(E.FRAME, sequence=max(self.last_seq, 0))
        text = f"{msg.service}: {msg.state} (pid {msg.pid})" + (" — restarted" if restarted else "")
        self.stream.log(
            E.service(msg.service), rr.TextLog(text, level="WARN" if restarted else "INFO")
        )

    def flush(self) -> None:
        self.stream.flush(timeout_sec=5.0)

    def close(self) -> None:
        self.stream.flush(timeout_sec=10.0)
        self.stream.disconnect()


def segment_path(path: Path) -> Path:
    """``path`` if free, else the first free ``<stem>.part<N>.rrd`` beside it."""
    if not path.exists():
        return path
    n = 1
    while (candidate := path.with_name(f"{path.stem}.part{n}{path.suffix}")).exists():
        n += 1
    return candidate


class SegmentedRecording:
    """A run written as segments of at most ``segment_s`` seconds (``<name>.rrd``,
    ``<name>.part1.rrd``, …, one recording id): the rerun stream holds memory until it is
    closed, so a long run closes one segment and opens the next. A writer restarted on an
    existing file starts the next segment instead of overwriting it. The reader takes the
    segments as one run. Times: seconds of ``clock``."""

    def __init__(
        self,
        output: Path,
        recording_id: str,
        scenario: Scenario,
        *,
        segment_s: float,
        viewer_url: str | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self._clock = clock
        self.output, self.recording_id, self.scenario = output, recording_id, scenario
        self.segment_s, self.viewer_url = segment_s, viewer_url
        self._reference: tuple[Image, np.ndarray | None] | None = None
        self._lens: Lens | None = None  # the images' camera, when it is not [camera]'s
        self._last_command = self._last_error = -1
        self.current = self._open()

    def _open(self) -> RunRecording:
        self.path = segment_path(self.output)
        self._opened = self._clock()
        rec = RunRecording(self.path, self.recording_id, self.scenario, self.viewer_url)
        if self._lens is not None:
            rec.set_lens(self._lens)
        if self._reference is not None:
            rec.log_reference(*self._reference)
        return rec

    @property
    def has_reference(self) -> bool:
        return self._reference is not None

    def log_reference(self, image: Image, keypoints_xy: np.ndarray | None = None) -> None:
        """The desired view, in this segment and every later one."""
        self._reference = (image, keypoints_xy)
        self.current.log_reference(image, keypoints_xy)

    def log(self, msg: Message) -> None:
        self.current.log(msg)
        self._lens = self.current.lens
        if isinstance(msg, Command):
            self._last_command = max(self._last_command, msg.seq)
        elif isinstance(msg, ServoError):
            self._last_error = max(self._last_error, msg.seq)

    @property
    def last_seq(self) -> int:
        return self.current.last_seq

    @property
    def completed(self) -> int:
        """The latest frame whose command and servo error (the loop's last words on a frame)
        are both recorded; −1 before any."""
        return min(self._last_command, self._last_error)

    def flush(self) -> bool:
        """Flush; start the next segment when this one is ``segment_s`` old (True then)."""
        if self._clock() - self._opened < self.segment_s:
            self.current.flush()
            return False
        last = self.current.last_seq
        self.current.close()
        self.current = self._open()
        self.current.last_seq = last
        return True

    def close(self) -> None:
        self.current.close()
