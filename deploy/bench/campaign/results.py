"""A campaign's results: each run's row (``TrialRow``, written atomically beside its recording
as ``trial-K-CONFIG.json``), the statistics of a configuration over its trials
(``ConfigSummary``), the campaign's result (``CampaignResult``, its ``--json``), resuming from
a folder of rows, and the tables printed at the end."""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Self

import numpy as np

from vservo.deploy.bench.common import fmt
from vservo.deploy.results import PoseErrorType, RunRow
from vservo.shared.config import ConfigError
from vservo.shared.geometry.kinematics import ArmPoseError, PlanarPoseError

MANIFEST = "campaign.json"  # what a campaign's folder holds results of: seed, limits, keep


@dataclass(frozen=True, kw_only=True)
class TrialRow(RunRow):
    """Trial ``trial`` of configuration ``config``: the run's row, its place on its stack
    (``episode``: 1 a fresh stack), and the files kept of it (``recording`` and ``log``,
    relative to the campaign's folder where the row is stored; None: not kept)."""

    trial: int
    config: str
    episode: int | None = None
    recording: str | None = None
    log: str | None = None

    @classmethod
    def read(cls, data: dict[str, Any], arm: bool) -> Self:
        """A row from its JSON, its pose error an arm's (``arm``) or a planar robot's."""
        return cls.from_json(data, ArmPoseError if arm else PlanarPoseError)


@dataclass(frozen=True)
class Iterations:
    """Iterations to convergence over the converged trials (None: none converged)."""

    median: float | None
    p90: float | None
    max: float | None


@dataclass(frozen=True)
class ConfigSummary:
    """A configuration over its trials: success rate, iterations, failures by cause and, over
    the trials that ran, the median final pose error (the pose error's ``medians``), the
    median path length over the straight line to the goal, the smallest share of the target
    in view, the inlier ratio (the median trial's median; the least on any frame), how close
    any joint came to its limits (an arm), and how many trials lost the target on a frame."""

    success_rate: float
    iterations: Iterations
    failures: dict[str, int]
    final_pose_error: dict[str, float | None]
    path_ratio: float | None
    min_target_in_view: float | None
    inlier_ratio: float | None
    inlier_ratio_min: float | None
    joint_limit_margin_rad: float | None
    trials_with_lost_frames: int
    trials: list[TrialRow]


@dataclass(frozen=True)
class CampaignResult:
    """The campaign's ``--json``: where and how it ran, its rate, and each configuration's
    summary (``success_rate``: the first configuration's)."""

    machine: dict[str, Any]
    scheduler: str | None
    workers: int | None
    trials: int
    seed: int
    runs_done: int
    runs_planned: int
    runs_resumed: int
    wall_s: float
    runs_per_hour: float | None
    interrupted: bool
    success_rate: float
    configurations: dict[str, ConfigSummary]
    benchmark: str = "campaign"


def _median(values: Sequence[float]) -> float | None:
    return float(np.median(values)) if values else None


def summarise(rows: Sequence[TrialRow], pose: PoseErrorType) -> ConfigSummary:
    """The statistics of one configuration's rows, whose runs report ``pose`` errors."""
    ok = [r for r in rows if r.converged]
    its = np.array([r.iterations for r in ok], dtype=float)
    causes: dict[str, int] = {}
    for r in rows:
        if not r.converged:
            cause = r.cause or "not-converged"
            causes[cause] = causes.get(cause, 0) + 1
    ran = [r for r in rows if r.ran]
    ratio = [
        r.path_length_m / r.straight_line_m
        for r in ran
        if r.path_length_m is not None and r.straight_line_m
    ]
    in_view = [r.min_target_in_view for r in ran if r.min_target_in_view is not None]
    inliers = [r.inlier_ratio for r in ran if r.inlier_ratio is not None]
    least = [r.inlier_ratio_min for r in ran if r.inlier_ratio_min is not None]
    margins = [r.joint_limit_margin_rad for r in ran if r.joint_limit_margin_rad is not None]
    return ConfigSummary(
        success_rate=len(ok) / len(rows) if rows else 0.0,
        iterations=Iterations(
            median=float(np.median(its)) if len(its) else None,
            p90=float(np.percentile(its, 90)) if len(its) else None,
            max=float(its.max()) if len(its) else None,
        ),
        failures=causes,
        final_pose_error=pose.medians([r.final_pose_error for r in ran if r.final_pose_error]),
        path_ratio=_median(ratio),
        min_target_in_view=min(in_view) if in_view else None,
        inlier_ratio=_median(inliers),
        inlier_ratio_min=min(least) if least else None,
        joint_limit_margin_rad=min(margins) if margins else None,
        trials_with_lost_frames=sum(1 for r in ran if r.lost_frames),
        trials=sorted(rows, key=lambda r: r.trial),
    )


def manifest(args: argparse.Namespace) -> dict[str, Any]:
    """What a campaign's results depend on, beyond the trial and the configuration."""
    return {
        "seed": args.seed,
        "max_iterations": args.max_iterations,
        "keep": args.keep,
        "scenario": str(Path(args.scenario).resolve()) if args.scenario else None,
    }


def results_done(
    out_dir: Path, args: argparse.Namespace, arm: dict[str, bool]
) -> dict[tuple[int, str], TrialRow]:
    """The results already in ``out_dir``, by (trial, configuration): none for a new campaign
    (a folder holding one is refused), those of the same campaign with ``--resume`` (one run
    with another seed, iteration limit or keep is refused: its results would not mix). A
    stack that failed is no result: that run is run again. ``arm``: whether each
    configuration drives an arm."""
    if not args.resume:
        taken = sorted(out_dir.glob("trial-*.rrd")) + sorted(out_dir.glob("trial-*.json"))
        taken += sorted(out_dir.glob("trial-*.log"))  # a manifest alone: nothing ran
        if taken:
            raise ConfigError(
                f"{out_dir} already holds a campaign's results ({taken[0].name} and "
                f"{len(taken) - 1} more): continue it with --resume, choose another folder "
                "with --out, or remove it"
            )
        return {}
    path = out_dir / MANIFEST
    if not path.exists():
        raise ConfigError(f"--resume: {out_dir} holds no campaign (no {MANIFEST})")
    try:
        was = json.loads(path.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise ConfigError(f"--resume: {path} is not a campaign's manifest ({exc})") from None
    differ = [
        f"--{k.replace('_', '-')} {was.get(k)}"
        for k, v in manifest(args).items()
        if was.get(k) != v
    ]
    if differ:
        raise ConfigError(
            f"--resume: the campaign in {out_dir} ran with {', '.join(differ)}: resume it with "
            "the same options, or start another with --out"
        )
    done = {}
    for path in sorted(out_dir.glob("trial-*.json")):
        try:
            data = json.loads(path.read_text(encoding="utf-8"))
            if data.get("config") not in arm:
                continue  # another campaign's configuration: not asked for
            row = TrialRow.read(data, arm[data["config"]])
        except (
            ValueError,
            KeyError,
            TypeError,
            AttributeError,
        ) as exc:  # not written by a campaign
            print(
                f"--resume: {path.name} is not a result ({exc}); that run is run again",
                file=sys.stderr,
            )
            continue
        if row.cause != "stack":
            done[row.trial, row.config] = row
    return done


def print_table(configs: dict[str, ConfigSummary]) -> None:
    """One row per configuration; the final pose error in the planar robots' columns or the
    arm's (|Δt| mm, |θu| °), "–" in the others."""
    print(
        f"\n{'configuration':<15}{'success':>9}{'median it.':>12}{'p90 it.':>9}"
        f"{'|ΔTx| cm':>10}{'|ΔTz| cm':>10}{'|Δθy| rad':>11}{'|Δt| mm':>9}{'|θu| °':>8}"
        f"{'path/line':>11}{'in view':>9}{'inliers':>9}{'lost':>6}  failures"
    )
    for n, c in configs.items():
        it, pe = c.iterations, c.final_pose_error
        fails = ", ".join(f"{k} {v}" for k, v in sorted(c.failures.items())) or "none"
        print(
            f"{n:<15}{100 * c.success_rate:>8.1f}%{fmt(it.median, '.0f'):>12}"
            f"{fmt(it.p90, '.0f'):>9}{fmt(pe.get('x_cm'), '.2f'):>10}"
            f"{fmt(pe.get('z_cm'), '.2f'):>10}{fmt(pe.get('theta_rad'), '.4f'):>11}"
            f"{fmt(pe.get('translation_mm'), '.2f'):>9}{fmt(pe.get('rotation_deg'), '.3f'):>8}"
            f"{fmt(c.path_ratio, '.2f'):>11}{fmt(c.min_target_in_view, '.0%'):>9}"
            f"{fmt(c.inlier_ratio, '.0%'):>9}"
            f"{c.trials_with_lost_frames:>6}  {fails}"
        )
    for n, c in configs.items():
        if c.joint_limit_margin_rad is not None:
            print(
                f"{n}: every joint stayed at least {c.joint_limit_margin_rad:.3f} rad inside "
                "its limits, on every frame of every trial"
            )


def print_failures(configs: dict[str, ConfigSummary]) -> None:
    """The failed runs grouped by configuration and cause, with their recordings and the
    command that overlays them; and where to look when a stack itself failed."""
    lines = []
    for n, c in configs.items():
        by_cause: dict[str, list[TrialRow]] = {}
        for r in c.trials:
            if not r.converged:
                by_cause.setdefault(r.cause or "not-converged", []).append(r)
        for cause, rows in sorted(by_cause.items()):
            trials = ", ".join(str(r.trial) for r in rows)
            lines.append(f"  {n} {cause} ({len(rows)}): trial(s) {trials}")
            recordings = [r.recording for r in rows if r.recording]
            if recordings:
                more = f"  (and {len(recordings) - 12} more)" if len(recordings) > 12 else ""
                lines.append(f"    vservo report {' '.join(recordings[:12])}{more}")
    if lines:
        print("\nfailures (each run's recording and services' log kept beside its result):")
        print("\n".join(lines))
    rows = sorted(
        (r for c in configs.values() for r in c.trials), key=lambda r: (r.config, r.trial)
    )
    for r in rows:
        if r.cause == "stack":  # the stack itself failed: say where to look
            print(f"\ntrial {r.trial} {r.config}: {r.error}")
            if r.log:
                print(f"  services' log: {r.log}")


def runs_per_hour(ran: int, wall_s: float) -> float | None:
    return ran / wall_s * 3600 if ran and wall_s > 0 else None
