"""``vservo report RUN.rrd [RUN2.rrd …] [--out DIR]``: plots in the style of the paper's
Figures 7–8 and a markdown summary, from recordings; several runs overlay for comparison.

Files written in DIR:
- ``positioning_errors.png``: ΔTx, ΔTz (cm) and Δθy (rad) against the iteration (Fig. 7);
- ``velocities.png``: the commanded velocity components against the iteration (Fig. 8);
- ``feature_error.png``: mean feature error (px, log scale) against the iteration;
- ``path.png``: the camera's path seen from above (x right, forward up, metres) with heading
  arrows, the goal and the target;
- ``summary.md``: one table row per run.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from vservo.shared.config import ConfigError, scenario_from_toml
from vservo.shared.geometry.frames import thetau_rotation
from vservo.shared.geometry.kinematics import PoseError, camera_position, path_length, pose_error
from vservo.shared.recording import RecordedRun, RecordingError, read_run
from vservo.shared.recording import entities as E


def _plot(runs: dict[str, RecordedRun], out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")  # files only, no display
    import matplotlib.pyplot as plt

    written = []
    panels = []
    if any(not r.arm for r in runs.values()):
        panels += [
            (E.pose("x_m"), "ΔTx (cm)", 100.0),
            (E.pose("z_m"), "ΔTz (cm)", 100.0),
            (E.pose("theta_rad"), "Δθy (rad)", 1.0),
        ]
    if any(r.arm for r in runs.values()):  # cdMc: translation in cm, θu in degrees
        panels += [
            (
                E.pose(n),
                f"{label} ({'cm' if n.endswith('_m') else '°'})",
                100.0 if n.endswith("_m") else 180.0 / np.pi,
            )
            for n, label in zip(
                E.ARM_POSE_NAMES, ("Δtx", "Δty", "Δtz", "θux", "θuy", "θuz"), strict=True
            )
        ]
    fig, axes = plt.subplots(len(panels), 1, figsize=(7, 2.3 * len(panels)), sharex=True)
    for ax, (name, label, scale) in zip(axes, panels, strict=True):
        for run_name, run in runs.items():
            f, v = run.signal(name)
            ax.plot(f, v * scale, label=run_name)
        ax.set_ylabel(label)
        ax.axhline(0.0, color="grey", linewidth=0.5)
        ax.grid(alpha=0.3)
    axes[0].set_title("Positioning errors")
    axes[-1].set_xlabel("iteration")
    axes[0].legend(fontsize=8)
    fig.tight_layout()
    written.append(out / "positioning_errors.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    components = sorted({n for r in runs.values() for n in r.series if n.startswith(E.command(""))})
    fig, axes = plt.subplots(max(1, len(components)), 1, figsize=(7, 7), sharex=True, squeeze=False)
    for ax, name in zip(axes[:, 0], components, strict=False):
        for run_name, run in runs.items():
            f, v = run.signal(name)
            ax.plot(f, v, label=run_name)
        unit = "rad/s" if name.endswith("rps") else "m/s"
        ax.set_ylabel(f"{name.split('/', 1)[1].split('_')[0]} ({unit})")
        ax.axhline(0.0, color="grey", linewidth=0.5)
        ax.grid(alpha=0.3)
    axes[0, 0].set_title("Velocities")
    axes[-1, 0].set_xlabel("iteration")
    axes[0, 0].legend(fontsize=8)
    fig.tight_layout()
    written.append(out / "velocities.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    fig, ax = plt.subplots(figsize=(7, 3.5))
    for run_name, run in runs.items():
        f, v = run.signal(E.MEAN_PX)
        ax.semilogy(f, np.maximum(v, 1e-3), label=run_name)
    ax.set_xlabel("iteration")
    ax.set_ylabel("mean feature error (px)")
    ax.set_title("Feature error")
    ax.grid(alpha=0.3, which="both")
    ax.legend(fontsize=8)
    fig.tight_layout()
    written.append(out / "feature_error.png")
    fig.savefig(written[-1], dpi=110)
    plt.close(fig)

    written.append(out / "path.png")
    _plot_path(plt, runs, written[-1])
    if any(r.arm for r in runs.values()):
        written.append(out / "joints.png")
        _plot_joints(plt, runs, written[-1])
    return written


def _plot_joints(plt: Any, runs: dict[str, RecordedRun], where: Path) -> None:
    """An arm's joint positions and velocities, one line per joint and run."""
    fig, axes = plt.subplots(2, 1, figsize=(7, 6), sharex=True)
    panels = (
        (axes[0], E.JOINT_NAMES, "joint positions (rad)"),
        (axes[1], E.JOINT_VELOCITY_NAMES, "joint velocities (rad/s)"),
    )
    for ax, names, label in panels:
        for run_name, run in runs.items():
            for i, name in enumerate(names):
                f, v = run.signal(E.joint(name))
                ax.plot(
                    f,
                    v,
                    linewidth=1,
                    label=f"{run_name} q{i + 1}" if len(runs) > 1 else f"q{i + 1}",
                )
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
    axes[0].set_title("Joints")
    axes[-1].set_xlabel("iteration")
    axes[0].legend(fontsize=7, ncol=4)
    fig.tight_layout()
    fig.savefig(where, dpi=110)
    plt.close(fig)


ARROWS = 12  # heading arrows along each path


def _poses(run: RecordedRun) -> np.ndarray:
    """(frames, 3) or (frames, 6) the true poses a run recorded, in frame order (none for a
    robot that reports no pose)."""
    names = E.pose_names(6 if run.arm else 3)
    frames = sorted(run.series.get(E.pose(names[0]), {}))
    return np.array([run.pose(f) for f in frames]).reshape(-1, len(names))


def _headings(poses: np.ndarray) -> np.ndarray:
    """The optical axis's (x, z) direction (N, 2) at each pose, seen from above."""
    if poses.shape[1] == 3:
        return np.column_stack([np.sin(poses[:, 2]), np.cos(poses[:, 2])])
    return np.array([thetau_rotation(p[3:])[[0, 2], 2] for p in poses])


def _plot_path(plt: Any, runs: dict[str, RecordedRun], where: Path) -> None:
    """The top-down view: each run's camera positions (x, z) in the desired camera's ground
    frame, ``ARROWS`` heading arrows along it, the goal and the target's trace."""
    fig, ax = plt.subplots(figsize=(6, 6))
    targets = set()
    for run_name, run in runs.items():
        poses = _poses(run)
        if not len(poses):
            continue
        xz = camera_position(poses)[:, [0, 2]]
        (line,) = ax.plot(xz[:, 0], xz[:, 1], label=run_name, linewidth=1.2)
        pick = np.linspace(0, len(poses) - 1, min(ARROWS, len(poses))).astype(int)
        heading = _headings(poses[pick])
        ax.quiver(
            xz[pick, 0],
            xz[pick, 1],
            heading[:, 0],
            heading[:, 1],
            color=line.get_color(),
            angles="xy",
            scale=25,
            width=0.004,
        )
        ax.plot(xz[0, 0], xz[0, 1], "o", color=line.get_color(), markersize=4)
        if run.scenario_toml:
            try:
                t = scenario_from_toml(run.scenario_toml).target
                targets.add((t.width_m, t.distance_m))
            except ConfigError:
                pass
    for width, distance in targets:
        ax.plot(
            [-width / 2, width / 2],
            [distance, distance],
            color="goldenrod",
            linewidth=4,
            label="target",
        )
    ax.quiver(
        [0.0], [0.0], [0.0], [1.0], color="green", angles="xy", scale=25, width=0.006, label="goal"
    )
    ax.set_xlabel("x (m, right)")
    ax.set_ylabel("z (m, forward)")
    ax.set_title("Path, seen from above")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(where, dpi=110)
    plt.close(fig)


@dataclass(frozen=True)
class ReportRow:
    """A recorded run's row of the report: its final errors (px; the pose error None for a
    real robot), its path length against the straight line from its start to the goal (m),
    the estimator's median hypotheses and inliers, and the files of a recording cut short."""

    run: str
    scenario: str | None
    frames: int
    first_below_threshold: int | None
    final_feature_error_px: float | None
    final_pose_error: PoseError | None
    path_length_m: float | None
    straight_line_m: float | None
    median_hypotheses: float | None
    median_inliers: float | None
    truncated: list[str]


def _row(name: str, run: RecordedRun) -> ReportRow:
    """A run's row (see ``ReportRow``)."""
    scenario = None
    threshold = None
    if run.scenario_toml:
        try:
            sc = scenario_from_toml(run.scenario_toml)
            scenario, threshold = sc.name, sc.control.convergence_px
        except ConfigError:
            scenario = "(unreadable scenario)"
    f, err = run.signal(E.MEAN_PX)
    poses = _poses(run)
    final = pose_error(poses[-1]) if len(poses) else None
    hyp = run.signal(E.estimator("hypotheses"))[1]
    inl = run.signal(E.estimator("inliers"))[1]
    converged_at = None
    if threshold is not None and len(err):
        below = np.flatnonzero(err < threshold)
        converged_at = int(f[below[0]]) if len(below) else None
    return ReportRow(
        run=name,
        scenario=scenario,
        frames=len(run.frames),
        first_below_threshold=converged_at,
        final_feature_error_px=float(err[-1]) if len(err) else None,
        final_pose_error=final,
        path_length_m=path_length(poses) if len(poses) else None,
        straight_line_m=float(np.linalg.norm(camera_position(poses[:1]))) if len(poses) else None,
        median_hypotheses=float(np.median(hyp)) if len(hyp) else None,
        median_inliers=float(np.median(inl)) if len(inl) else None,
        truncated=[str(p) for p in run.truncated],
    )


def _fmt(v: float | None, spec: str) -> str:
    return "–" if v is None else format(v, spec)


def cmd_report(args: argparse.Namespace) -> int:
    runs: dict[str, RecordedRun] = {}
    for p in args.recordings:
        label, k = Path(p).stem, 2
        while label in runs:  # two runs of the same file name: keep both
            label, k = f"{Path(p).stem} ({k})", k + 1
        try:
            runs[label] = read_run(p)
        except RecordingError as exc:
            print(f"vservo report: {exc}", file=sys.stderr)
            return 2
    out = Path(args.out or Path("runs") / f"report-{Path(args.recordings[0]).stem}")
    out.mkdir(parents=True, exist_ok=True)
    pictures = _plot(runs, out)
    rows = [_row(n, r) for n, r in runs.items()]
    lines = [
        "# vservo report",
        "",
        "| run | scenario | frames | first frame under the threshold | final feature error (px) "
        "| final ΔTx (cm) | ΔTz (cm) | Δθy (rad) | arm: \\|Δt\\| (mm) | \\|θu\\| (°) "
        "| path (m) | straight line (m) | median hypotheses | median inliers |",
        "| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: "
        "| ---: | ---: |",
    ]
    for r in rows:
        pe = r.final_pose_error.cells() if r.final_pose_error is not None else {}
        lines.append(
            f"| {r.run} | {r.scenario} | {r.frames} "
            f"| {_fmt(r.first_below_threshold, 'd')} "
            f"| {_fmt(r.final_feature_error_px, '.3f')} "
            f"| {_fmt(pe.get('x_cm'), '+.2f')} | {_fmt(pe.get('z_cm'), '+.2f')} "
            f"| {_fmt(pe.get('theta_rad'), '+.4f')} "
            f"| {_fmt(pe.get('translation_mm'), '.2f')} | {_fmt(pe.get('rotation_deg'), '.3f')} "
            f"| {_fmt(r.path_length_m, '.2f')} "
            f"| {_fmt(r.straight_line_m, '.2f')} | {_fmt(r.median_hypotheses, '.0f')} "
            f"| {_fmt(r.median_inliers, '.0f')} |"
        )
    for r in rows:
        if r.truncated:
            lines.append(f"\n{r.run}: cut short ({', '.join(r.truncated)}); read up to the cut.")
    lines += [""] + [f"![{p.stem}]({p.name})" for p in pictures] + [""]
    (out / "summary.md").write_text("\n".join(lines), encoding="utf-8")
    print(f"report in {out}/: summary.md, " + ", ".join(p.name for p in pictures))
    return 0


def add_parser(sub: Any) -> None:
    p = sub.add_parser("report", help="plots (paper Figs. 7–8) and a summary of recordings")
    p.add_argument("recordings", nargs="+", help=".rrd files; several overlay")
    p.add_argument("--out", default=None, help="output folder (default runs/report-<name>)")
    p.set_defaults(func=cmd_report)
