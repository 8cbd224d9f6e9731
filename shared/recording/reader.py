"""Reading a run back from its recording (one file or several segments) through the rerun
SDK's own reader; a file cut short is read up to its last whole message
(``shared.recording.salvage``)."""

from __future__ import annotations

import dataclasses
import functools
import tempfile
import tomllib
import warnings
from collections import defaultdict
from pathlib import Path
from typing import Any

import numpy as np
import rerun as rr

from vservo.shared.codec import decode_image
from vservo.shared.geometry.lens import Lens
from vservo.shared.messages import State
from vservo.shared.recording import entities as E
from vservo.shared.recording.salvage import complete_prefix
from vservo.shared.recording.writer import vservo_version

RRD_MAGIC = b"RRF2"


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
        cut = complete_prefix(data)
        if cut >= len(data):
            # Whole by the framing, yet unreadable: the writer was killed while it wrote the
            # footer, whose index points past the end. Read what came before the footer:
            # without its last byte the last message is partial, so this is where it starts.
            cut = complete_prefix(data[:-1])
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
    ``reference``: the desired view or None; ``lens``: the camera the images came from
    (``meta/camera``; None in a recording without it); ``truncated``: files cut short (read
    up to their last whole message); ``meta``: ``meta/recording`` (``format``, ``vservo``,
    ``mode``, ``images``, ``bus_encoding``; empty in a recording of layout 1, which had
    none)."""

    paths: list[Path]
    recording_id: str | None
    scenario_toml: str | None
    reference: np.ndarray | None
    images: dict[int, np.ndarray]
    stamps: dict[int, float]
    series: dict[str, dict[int, float]]
    truncated: list[Path]
    lens: Lens | None = None
    meta: dict[str, str | int] = dataclasses.field(default_factory=dict)

    @property
    def frames(self) -> list[int]:
        return sorted(self.images)

    @property
    def format(self) -> int:
        """The recording layout's number (``entities.FORMAT``; 1: before it was written)."""
        return int(self.meta.get("format", 1))

    @property
    def mode(self) -> str:
        """``lockstep`` or ``realtime``: how the run was driven."""
        if "mode" in self.meta:
            return str(self.meta["mode"])
        if self.scenario_toml is None:
            return "lockstep"
        run = tomllib.loads(self.scenario_toml).get("run", {})
        return str(run.get("mode", "lockstep"))

    @property
    def commanded(self) -> list[int]:
        """The frames the live pipeline turned into a command and an error, in order: in
        lockstep every frame, in real time the ones it did not skip."""
        names = [n for n in self.series if n.startswith(E.command(""))]
        with_command = set().union(*(self.series[n] for n in names)) if names else set()
        errors = self.series.get(E.ERROR_NORM, {})
        return [f for f in self.frames if f in with_command and f in errors]

    def replay_frames(self, mode: str) -> list[int]:
        """The frames a replay in ``mode`` sends: every recorded frame, but for a lockstep
        replay of a real-time run, the frames the live pipeline processed (``commanded``), so
        that the controller sees the same frames with the same stamps as it did live."""
        if mode == "lockstep" and self.mode == "realtime":
            return self.commanded
        return self.frames

    def format_error(self) -> str | None:
        """Why today's reader cannot take this recording's numbers at their word (another
        layout), or None."""
        if self.format == E.FORMAT:
            return None
        by = f"vservo {self.meta['vservo']}" if "vservo" in self.meta else "a vservo before 0.2"
        return (
            f"{self.paths[0]}: recording layout {self.format} (written by {by}); this "
            f"vservo {vservo_version()} reads layout {E.FORMAT}: check it with the version "
            "that wrote it, or record it again"
        )

    def inexact_images(self) -> str | None:
        """Why the recorded camera images are not the pixels the features service consumed
        (then no replay can reproduce the run exactly), or None."""
        if self.meta.get("images") != "jpeg" or self.meta.get("bus_encoding") == "jpeg":
            return None
        return (
            f"{self.paths[0]}: its camera images were re-encoded as JPEG by the recorder "
            '(recording.images = "jpeg", the real-time default): they are not the pixels the '
            'features service saw. Record with camera.encoding = "jpeg" (images travel as '
            'JPEG and the recorder keeps those bytes) or recording.images = "png" (lossless)'
        )

    def value(self, name: str, frame: int, default: float = 0.0) -> float:
        """One scalar series' value at ``frame`` (``default`` where it was not recorded)."""
        return self.series.get(name, {}).get(frame, default)

    @functools.cached_property
    def robot_model(self) -> str:
        """The robot the run drove, as its scenario says (``[robot] model``: ``planar3``,
        ``unicycle`` or ``arm``; ``planar3`` where the scenario leaves it to its default).
        ``RecordingError`` for a recording without a scenario."""
        if self.scenario_toml is None:
            raise RecordingError(f"{self.paths[0]}: holds no scenario: which robot ran is unknown")
        try:
            robot = tomllib.loads(self.scenario_toml).get("robot", {})
        except tomllib.TOMLDecodeError as exc:
            raise RecordingError(f"{self.paths[0]}: its scenario is not TOML ({exc})") from None
        return str(robot.get("model", "planar3"))

    @property
    def arm(self) -> bool:
        """Whether an arm ran (its pose is 6-DOF, and it has joints)."""
        return self.robot_model == "arm"

    def pose(self, frame: int) -> np.ndarray:
        """The true pose the simulator had at ``frame``: (3,) (x_m, z_m, theta_rad) of a planar
        robot, (6,) cdMc (t m, θu rad) of an arm."""
        names = E.pose_names(6 if self.arm else 3)
        return np.array([self.value(E.pose(n), frame) for n in names])

    def twist(self, frame: int) -> np.ndarray:
        """The camera twist applied in the tick before ``frame``: (3,) (vx, vz, ωy), or (6,)
        for an arm."""
        names = E.twist_names(6 if self.arm else 3)
        return np.array([self.value(E.twist(n), frame) for n in names])

    def joints(self, frame: int) -> np.ndarray | None:
        """An arm's joint positions (7,) at ``frame``; None for a planar robot."""
        if not self.arm:
            return None
        return np.array([self.value(E.joint(n), frame) for n in E.JOINT_NAMES])

    def state(self, frame: int, mode: str, dt_s: float) -> State:
        """The simulator's state at ``frame`` as recorded (an arm's joints too, not its
        skeleton), stamped as recorded or at ``frame`` × ``dt_s``."""
        velocities = None
        if self.arm:
            velocities = np.array([self.value(E.joint(n), frame) for n in E.JOINT_VELOCITY_NAMES])
        return State(
            seq=frame,
            stamp=self.stamps.get(frame, frame * dt_s),
            pose=self.pose(frame),
            twist=self.twist(frame),
            mode=mode,
            joints=self.joints(frame),
            joint_velocities=velocities,
        )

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
        try:  # the decoder the features service uses on images that travel encoded
            return decode_image(bytes(blob[0]))
        except ValueError:
            return None
    return None


def _lens(batch: Any) -> Lens | None:
    """The lens of a ``meta/camera`` row (a recording from before lenses: a pinhole)."""
    row = batch.to_pylist()[-1]
    try:
        fx, fy, cx, cy = (float(row[k][0]) for k in ("fx", "fy", "cx", "cy"))
        K = np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
        model = row["distortion_model"][0] if row.get("distortion_model") else "plumb_bob"
        coefficients = np.array(row.get("distortion") or [], dtype=np.float64)
        size = int(row["width"][0]), int(row["height"][0])
        return Lens(K, *size, model, coefficients)  # type: ignore[arg-type]  # checked there
    except (KeyError, IndexError, TypeError, ValueError):
        return None


def _meta(batch: Any) -> dict[str, str | int]:
    """The fields of a ``meta/recording`` row (scalars: a string or an integer each)."""
    row = batch.to_pylist()[-1]
    out: dict[str, str | int] = {}
    for key in ("format", "vservo", "mode", "images", "bus_encoding"):
        value = row.get(key)
        if value:
            out[key] = int(value[0]) if key == "format" else str(value[0])
    return out


def read_run(path: str | Path) -> RecordedRun:
    """Read a recording and its later segments (``<name>.partN.rrd``); raise
    ``RecordingError`` with the file and the reason when one cannot be read."""
    files = segments(Path(path))
    images: dict[int, np.ndarray] = {}
    stamps: dict[int, float] = {}
    series: dict[str, dict[int, float]] = defaultdict(dict)
    scenario = None
    reference = None
    lens = None
    meta: dict[str, str | int] = {}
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
                if entity == E.SCENARIO and "TextDocument:text" in names:
                    scenario = batch.column("TextDocument:text")[0].as_py()[0]
                elif entity == E.REFERENCE:
                    reference = _decode_image(batch, 0)
                elif entity == E.CAMERA_META:
                    lens = _lens(batch) or lens
                elif entity == E.RECORDING_META:
                    meta = _meta(batch)
                continue
            if E.FRAME not in names:
                continue
            frames = batch.column(E.FRAME).to_pylist()
            sim = (
                # as int64 ns: a duration of real (ROS 2 header) stamps is not whole µs, which
                # a datetime.timedelta cannot hold
                batch.column(E.SIM_TIME).cast("int64").to_pylist()
                if E.SIM_TIME in names
                else [None] * len(frames)
            )
            if entity == E.IMAGE:
                for row, fr in enumerate(frames):
                    img = _decode_image(batch, row)
                    if img is not None and fr is not None:
                        images[int(fr)] = img
                        t = sim[row]
                        if t is not None:
                            stamps[int(fr)] = t / 1e9  # correctly rounded: 0.3 s is 0.3
            elif "Scalars:scalars" in names:
                col = batch.column("Scalars:scalars").to_pylist()
                for fr, v in zip(frames, col, strict=True):
                    if fr is not None and v:
                        series[entity][int(fr)] = float(v[0])
    if not images and not series:
        raise RecordingError(f"{files[0]}: holds no frames of a vservo run")
    stamps.update(series.pop(E.STAMP, {}))  # exact where recorded (sim_time is whole ns)
    return RecordedRun(
        paths=files,
        recording_id=recording_id,
        scenario_toml=scenario,
        reference=reference,
        images=images,
        stamps=stamps,
        series=dict(series),
        truncated=truncated,
        lens=lens,
        meta=meta,
    )
