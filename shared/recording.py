"""A run in a rerun recording: what goes where when logging, and reading it back.

Timelines: ``frame`` (sequence: the simulator tick of the message) and ``sim_time``
(duration: the tick's simulated time). Both come from the message, never from arrival time.

Entity tree (pixels: x right, y down, origin at the centre of the top-left pixel):
    scenario                          the effective scenario as TOML (static)
    meta/camera                       intrinsics fx, fy, cx, cy, width, height (static)
    reference/image                   the desired view (static); …/keypoints, …/target
    camera                            placed right of the reference in the composite view
    camera/image                      current image (raw, PNG or JPEG: ``[recording]``)
    camera/image/keypoints            every current keypoint
    camera/image/inliers, …/outliers  matched points kept / rejected by the estimator
    camera/image/target               the target outline transferred by the estimated H
    matches/inliers, matches/outliers lines from reference to current points (composite view)
    servo/error                       the feature error vector e = s − s* (normalised, 2N)
    servo/error_norm, servo/mean_px, servo/n_features, servo/n_inliers, servo/gain
    command/<component>               velocity command (m/s, rad/s)
    pose/x_m, pose/z_m, pose/theta_rad  true pose = pose error (ΔTx, ΔTz, Δθy) from the simulator
    twist/<component>                 twist applied in the previous tick
    timing/<stage>_ms                 per-stage wall time
    estimator/<stat>, estimator/stop_reason   robust estimator telemetry
    services/<name>                   status changes and restarts (text log)

``read_run`` reads one or several segment files back through the rerun SDK's reader.
"""

from __future__ import annotations

import dataclasses
import tempfile
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from shared.config import Scenario, to_toml
from shared.geometry.camera import intrinsic_matrix, project, target_corners
from shared.geometry.homography import transfer
from shared.messages import Command, Image, Matches, Message, ServoError, State, Status

COMMAND_NAMES = {"planar3": ("vx_mps", "vz_mps", "wy_rps"), "unicycle": ("v_mps", "w_rps")}
TWIST_NAMES = ("vx_mps", "vz_mps", "wy_rps")
POSE_NAMES = ("x_m", "z_m", "theta_rad")
INLIER_COLOUR = (40, 220, 60)
OUTLIER_COLOUR = (230, 40, 40)
TARGET_COLOUR = (255, 200, 0)
GAP_PX = 16  # between the reference and the current image in the composite view
RRD_MAGIC = b"RRF2"


def blueprint() -> rrb.Blueprint:
    """The default layout: the camera and the matches composite on the left, the curves
    on the right."""
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="camera", origin="/camera"),
                rrb.Spatial2DView(
                    name="matches",
                    origin="/",
                    contents=["/reference/**", "/camera/**", "/matches/**"],
                ),
            ),
            rrb.Vertical(
                rrb.TimeSeriesView(
                    name="feature error",
                    origin="/servo",
                    contents=["/servo/mean_px", "/servo/error_norm"],
                ),
                rrb.TimeSeriesView(name="velocities", origin="/command"),
                rrb.TimeSeriesView(name="pose error", origin="/pose"),
                rrb.TimeSeriesView(name="timings (ms)", origin="/timing"),
                rrb.TimeSeriesView(name="estimator", origin="/estimator"),
            ),
            column_shares=[3, 2],
        ),
        rrb.TimePanel(state="collapsed"),
    )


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
        cam = scenario.camera
        self.K = intrinsic_matrix(cam)
        self.width = cam.width
        self.stream.log(
            "scenario", rr.TextDocument(to_toml(scenario), media_type="text/plain"), static=True
        )
        self.stream.log(
            "meta/camera",
            rr.AnyValues(
                fx=cam.fx, fy=cam.fy, cx=cam.cx, cy=cam.cy, width=cam.width, height=cam.height
            ),
            static=True,
        )
        self.stream.log(
            "camera", rr.Transform3D(translation=[cam.width + GAP_PX, 0.0, 0.0]), static=True
        )
        self.target_ref = project(target_corners(scenario.target), self.K)  # (4, 2) pixels
        self.last_seq = -1
        self._status: dict[str, tuple[str, int]] = {}

    def _at(self, msg: Message) -> None:
        self.stream.set_time("frame", sequence=msg.seq)
        self.stream.set_time("sim_time", duration=msg.stamp)
        self.last_seq = max(self.last_seq, msg.seq)

    def _image(self, pixels: np.ndarray) -> Any:
        fmt = self.scenario.recording
        images = fmt.image_format(self.scenario.run.mode)
        if images == "raw":
            return rr.Image(pixels)
        if images == "png":
            ok, buf = cv2.imencode(".png", cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR))
            if not ok:
                raise RuntimeError("PNG encoding failed")
            return rr.EncodedImage(contents=buf.tobytes(), media_type="image/png")
        return rr.Image(pixels).compress(jpeg_quality=fmt.jpeg_quality)

    def log_reference(self, image: Image, keypoints_xy: np.ndarray | None = None) -> None:
        """The desired view and its features, once (static)."""
        rec = self.stream
        rec.log("reference/image", self._image(image.pixels), static=True)
        if keypoints_xy is not None:
            rec.log("reference/image/keypoints", rr.Points2D(keypoints_xy, radii=1.5), static=True)
        closed = np.vstack([self.target_ref, self.target_ref[:1]])
        rec.log(
            "reference/image/target", rr.LineStrips2D([closed], colors=TARGET_COLOUR), static=True
        )

    def log(self, msg: Message) -> None:
        if isinstance(msg, Status):
            self._log_status(msg)
            return
        self._at(msg)
        rec = self.stream
        if isinstance(msg, State):
            for name, value in zip(POSE_NAMES, msg.pose, strict=True):
                rec.log(f"pose/{name}", rr.Scalars(float(value)))
            for name, value in zip(TWIST_NAMES, msg.twist, strict=True):
                rec.log(f"twist/{name}", rr.Scalars(float(value)))
        elif isinstance(msg, Image):
            rec.log("camera/image", self._image(msg.pixels))
        elif isinstance(msg, Matches):
            self._log_matches(msg)
        elif isinstance(msg, ServoError):
            rec.log("servo/error", rr.BarChart(msg.error))
            rec.log("servo/error_norm", rr.Scalars(msg.error_norm))
            rec.log("servo/mean_px", rr.Scalars(msg.mean_px))
            rec.log("servo/n_features", rr.Scalars(float(msg.n_features)))
            rec.log("servo/gain", rr.Scalars(msg.gain))
            rec.log("timing/control_ms", rr.Scalars(msg.control_ms))
        elif isinstance(msg, Command):
            for name, value in zip(COMMAND_NAMES[msg.model], msg.values, strict=True):
                rec.log(f"command/{name}", rr.Scalars(float(value)))

    def _log_matches(self, msg: Matches) -> None:
        rec = self.stream
        inl = msg.inlier
        rec.log("camera/image/keypoints", rr.Points2D(msg.keypoints_xy, radii=1.5))
        rec.log(
            "camera/image/inliers",
            rr.Points2D(msg.current_xy[inl], colors=INLIER_COLOUR, radii=3.0),
        )
        rec.log(
            "camera/image/outliers",
            rr.Points2D(msg.current_xy[~inl], colors=OUTLIER_COLOUR, radii=3.0),
        )
        shift = np.array([self.width + GAP_PX, 0.0], np.float32)
        for name, sel, colour in (
            ("inliers", inl, INLIER_COLOUR),
            ("outliers", ~inl, OUTLIER_COLOUR),
        ):
            strips = np.stack([msg.desired_xy[sel], msg.current_xy[sel] + shift], axis=1)
            rec.log(f"matches/{name}", rr.LineStrips2D(strips, colors=colour, radii=0.5))
        if msg.homography is not None:
            outline = transfer(msg.homography, self.target_ref)
            closed = np.vstack([outline, outline[:1]])
            rec.log("camera/image/target", rr.LineStrips2D([closed], colors=TARGET_COLOUR))
        else:
            rec.log("camera/image/target", rr.Clear(recursive=False))
        for stage, ms in msg.timings_ms.items():
            rec.log(f"timing/{stage}_ms", rr.Scalars(ms))
        rec.log("servo/n_inliers", rr.Scalars(float(np.count_nonzero(inl))))
        for stat, value in msg.estimator_stats.items():
            rec.log(f"estimator/{stat}", rr.Scalars(float(value)))
        if msg.stop_reason:
            rec.log("estimator/stop_reason", rr.TextLog(msg.stop_reason))

    def _log_status(self, msg: Status) -> None:
        """A line per change of a service's state or pid (a new pid is a restart)."""
        key = (msg.state, msg.pid)
        if self._status.get(msg.service) == key:
            return
        restarted = msg.service in self._status and self._status[msg.service][1] != msg.pid
        self._status[msg.service] = key
        self.stream.set_time("frame", sequence=max(self.last_seq, 0))
        text = f"{msg.service}: {msg.state} (pid {msg.pid})" + (" — restarted" if restarted else "")
        self.stream.log(
            f"services/{msg.service}", rr.TextLog(text, level="WARN" if restarted else "INFO")
        )

    def flush(self) -> None:
        self.stream.flush(timeout_sec=5.0)

    def close(self) -> None:
        self.stream.flush(timeout_sec=10.0)
        self.stream.disconnect()


# ----------------------------------------------------------------------------- reading
class RecordingError(Exception):
    """A recording that cannot be read: the message says which file and why."""


def rrd_version(path: Path) -> tuple[int, int, int]:
    """The rerun version that wrote ``path`` (from the RRD stream header)."""
    try:
        head = path.read_bytes()[:8]
    except OSError as exc:
        raise RecordingError(f"{path}: cannot read ({exc})") from None
    if len(head) < 8 or head[:4] != RRD_MAGIC:
        raise RecordingError(f"{path}: not a rerun recording (no RRD header)")
    return head[4], head[5], head[6]


def _complete_prefix(data: bytes) -> int:
    """Bytes of ``data`` that hold whole messages: after the 12-byte stream header, each
    message is a 16-byte header (kind, length: little-endian u64) and its payload. A file
    cut short by a killed writer ends in a partial message; this is where it starts."""
    pos = 12
    while pos + 16 <= len(data):
        length = int.from_bytes(data[pos + 8 : pos + 16], "little")
        if pos + 16 + length > len(data):
            break
        pos += 16 + length
    return pos


def _read(path: Path) -> tuple[list[Any], str | None]:
    from rerun.chunk import RrdReader

    reader = RrdReader(path)
    ids = [e.recording_id for e in reader.recordings() if e.kind == "recording"]
    return reader.stream().to_chunks(), (ids[0] if ids else None)


def _chunks(path: Path) -> tuple[list[Any], bool, str | None]:
    """All chunks of one file, whether its tail was cut short (then read up to it), and its
    recording id."""
    if not path.exists():
        raise RecordingError(f"{path}: no such file")
    major, minor, patch = rrd_version(path)
    ours = tuple(int(x) for x in rr.__version__.split(".")[:2])
    if (major, minor) != ours:
        raise RecordingError(
            f"{path}: written by rerun {major}.{minor}.{patch}, this build reads "
            f"{rr.__version__}; open it with that version "
            f"(pip install rerun-sdk=={major}.{minor}.*) "
            "or re-record it"
        )
    try:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")  # "no footer": a recording cut short, handled below
            chunks, rid = _read(path)
        return chunks, False, rid
    except (RuntimeError, ValueError, OSError) as first:
        data = path.read_bytes()
        cut = _complete_prefix(data)
        if cut >= len(data) or cut <= 12:
            raise RecordingError(f"{path}: corrupt recording ({first})") from None
        with tempfile.TemporaryDirectory() as tmp:
            salvaged = Path(tmp) / path.name
            salvaged.write_bytes(data[:cut])
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")
                    chunks, rid = _read(salvaged)
                return chunks, True, rid
            except (RuntimeError, ValueError, OSError) as exc:
                raise RecordingError(f"{path}: corrupt recording ({exc})") from None


def segments(path: Path) -> list[Path]:
    """``path`` and the segments a restarted recorder wrote beside it, in order."""
    parts = sorted(
        path.parent.glob(f"{path.stem}.part*{path.suffix}"),
        key=lambda p: (
            int(p.stem.rsplit(".part", 1)[1]) if p.stem.rsplit(".part", 1)[1].isdigit() else 0
        ),
    )
    return [path, *parts]


@dataclasses.dataclass
class RecordedRun:
    """What a run recorded, by frame. ``images``: frame → (H, W, 3) uint8; ``series``:
    entity path (``servo/mean_px``, ``command/vx_mps``, ``pose/x_m``, …) → {frame: value};
    ``stamps``: frame → sim time (s); ``scenario_toml``: the scenario it ran;
    ``reference``: the desired view or None; ``truncated``: files cut short (read up to
    their last whole message)."""

    paths: list[Path]
    recording_id: str | None
    scenario_toml: str | None
    reference: np.ndarray | None
    images: dict[int, np.ndarray]
    stamps: dict[int, float]
    series: dict[str, dict[int, float]]
    truncated: list[Path]

    @property
    def frames(self) -> list[int]:
        return sorted(self.images)

    def signal(self, name: str) -> tuple[np.ndarray, np.ndarray]:
        """(frames, values) of one scalar series, sorted by frame."""
        d = self.series.get(name, {})
        f = np.array(sorted(d), dtype=np.int64)
        return f, np.array([d[k] for k in f], dtype=np.float64)


def _decode_image(batch: Any, row: int) -> np.ndarray | None:
    names = batch.schema.names
    if "Image:buffer" in names:
        buf = batch.column("Image:buffer")[row].as_py()
        fmt = batch.column("Image:format")[row].as_py()
        if not buf or not fmt:
            return None
        f = fmt[0]
        data = np.frombuffer(bytes(buf[0]), dtype=np.uint8)
        h, w = int(f["height"]), int(f["width"])
        return data.reshape(h, w, -1) if data.size != h * w else data.reshape(h, w)
    if "EncodedImage:blob" in names:
        blob = batch.column("EncodedImage:blob")[row].as_py()
        if not blob:
            return None
        bgr = cv2.imdecode(np.frombuffer(bytes(blob[0]), np.uint8), cv2.IMREAD_COLOR)
        return None if bgr is None else cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return None


def read_run(path: str | Path) -> RecordedRun:
    """Read a recording and its later segments (``<name>.partN.rrd``); raise
    ``RecordingError`` with the file and the reason when one cannot be read."""
    files = segments(Path(path))
    images: dict[int, np.ndarray] = {}
    stamps: dict[int, float] = {}
    series: dict[str, dict[int, float]] = defaultdict(dict)
    scenario = None
    reference = None
    recording_id = None
    truncated = []
    for f in files:
        chunks, cut, rid = _chunks(f)
        recording_id = recording_id or rid
        if cut:
            truncated.append(f)
        for c in chunks:
            entity = str(c.entity_path).lstrip("/")
            batch = c.to_record_batch()
            names = batch.schema.names
            if c.is_static:
                if entity == "scenario" and "TextDocument:text" in names:
                    scenario = batch.column("TextDocument:text")[0].as_py()[0]
                elif entity == "reference/image":
                    reference = _decode_image(batch, 0)
                continue
            if "frame" not in names:
                continue
            frames = batch.column("frame").to_pylist()
            sim = (
                batch.column("sim_time").to_pylist()
                if "sim_time" in names
                else [None] * len(frames)
            )
            if entity == "camera/image":
                for row, fr in enumerate(frames):
                    img = _decode_image(batch, row)
                    if img is not None and fr is not None:
                        images[int(fr)] = img
                        t = sim[row]
                        if t is not None:
                            stamps[int(fr)] = t.total_seconds()
            elif "Scalars:scalars" in names:
                col = batch.column("Scalars:scalars").to_pylist()
                for fr, v in zip(frames, col, strict=True):
                    if fr is not None and v:
                        series[entity][int(fr)] = float(v[0])
    if not images and not series:
        raise RecordingError(f"{files[0]}: holds no frames of a vservo run")
    return RecordedRun(
        paths=files,
        recording_id=recording_id,
        scenario_toml=scenario,
        reference=reference,
        images=images,
        stamps=stamps,
        series=dict(series),
        truncated=truncated,
    )
