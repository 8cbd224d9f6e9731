"""Two recordings of a run in one rerun recording, on one frame timeline, for ``vservo view
BASE OTHER``: each run's camera images and signals under ``base/`` and ``other/``, the
deviation |other − base| of every signal both hold under ``deviation/``, and, under
``parting``, a line at the first frame where each stage of the pipeline
(``compare.STAGES``: features, matches, homography, error, command) differs between them."""

from __future__ import annotations

from pathlib import Path

import rerun as rr
import rerun.blueprint as rrb

from vservo.shared.recording import entities as E
from vservo.shared.recording.compare import STAGES, deviations, parting
from vservo.shared.recording.reader import RecordedRun

BASE, OTHER, DEVIATION, PARTING = "base", "other", "deviation", "parting"


def _curves(root: str, stage_names: tuple[str, ...]) -> list[str]:
    return [f"/{root}/{n}" for n in stage_names]


def blueprint() -> rrb.Blueprint:
    """Both cameras on the left; per stage, both runs' curves; the deviations; the parting
    log."""
    plots = [
        rrb.TimeSeriesView(
            name=f"{stage}: base and other",
            origin="/",
            contents=_curves(BASE, names) + _curves(OTHER, names),
        )
        for stage, names in STAGES
    ]
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(
                rrb.Spatial2DView(name="base camera", origin=f"/{BASE}/{E.CAMERA}"),
                rrb.Spatial2DView(name="other camera", origin=f"/{OTHER}/{E.CAMERA}"),
            ),
            rrb.Vertical(*plots),
            rrb.Vertical(
                rrb.TimeSeriesView(name="|other − base|", origin=f"/{DEVIATION}"),
                rrb.TextLogView(name="where the runs part", origin=f"/{PARTING}"),
            ),
            column_shares=[2, 3, 2],
        ),
        rrb.TimePanel(state="expanded"),
    )


def write_side_by_side(base: RecordedRun, other: RecordedRun, path: Path) -> dict[str, int]:
    """Write the comparison recording at ``path``; returns the first frame each stage parts
    at (``compare.parting``)."""
    rec = rr.RecordingStream("vservo-compare")
    rec.save(str(path), default_blueprint=blueprint())
    parts = parting(base.series, other.series)
    dev = deviations(base.series, other.series)
    for root, run in ((BASE, base), (OTHER, other)):
        rec.log(f"{root}/{E.SCENARIO}", rr.TextDocument(run.scenario_toml or ""), static=True)
        rec.log(
            f"{root}/name", rr.TextDocument(str(run.paths[0]), media_type="text/plain"), static=True
        )
        for frame, pixels in sorted(run.images.items()):
            rec.set_time(E.FRAME, sequence=frame)
            rec.log(f"{root}/{E.IMAGE}", rr.Image(pixels).compress(jpeg_quality=85))
        for name, values in run.series.items():
            for frame, value in values.items():
                rec.set_time(E.FRAME, sequence=frame)
                rec.log(f"{root}/{name}", rr.Scalars(value))
    for name, values in dev.items():
        for frame, value in values.items():
            rec.set_time(E.FRAME, sequence=frame)
            rec.log(f"{DEVIATION}/{name}", rr.Scalars(value))
    for stage, frame in sorted(parts.items(), key=lambda kv: kv[1]):
        names = dict(STAGES)[stage]
        where = ", ".join(
            f"{n} {base.series[n][frame]:.6g} → {other.series[n][frame]:.6g}"
            for n in names
            if frame in dev.get(n, {}) and dev[n][frame] > 0
        )
        rec.set_time(E.FRAME, sequence=frame)
        rec.log(PARTING, rr.TextLog(f"{stage} part at frame {frame}: {where}", level="WARN"))
    if not parts:
        rec.log(PARTING, rr.TextLog("the two runs do not part", level="INFO"), static=True)
    rec.flush(timeout_sec=10.0)
    rec.disconnect()
    return parts
