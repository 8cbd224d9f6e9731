"""``vservo bench servo``: the paper's experiments, every detector × estimator, in lockstep.

One ``vservo run`` per combination (its own Zenoh port and robot namespace), the paper's
numbers beside ours. "Mismatches": kept inliers more than ``runner.MISMATCH_PX`` from where
the true homography (from the simulator's pose) puts them, summed over the run.
"""

from __future__ import annotations

import argparse
import io
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vservo.deploy.bench.common import fmt, machine_info
from vservo.deploy.catalogue import load_scenario
from vservo.deploy.interrupt import keep_on_interrupt
from vservo.deploy.output import write_json
from vservo.deploy.processes import free_endpoint
from vservo.deploy.results import RunRow
from vservo.deploy.runner import RunFailed, RunOptions, run
from vservo.deploy.supervisor import SupervisorError

PAPER_SCENARIOS = ("paper-exp1", "table1-brightness", "table1-rotation", "table1-scale")
# The paper's iteration counts (Section 4 and Table 1), SURF + PROSAC unless noted.
PAPER_ITERATIONS = {
    ("paper-exp1", "prosac"): 70,
    ("paper-exp1", "ransac"): 400,
    ("table1-brightness", "prosac"): 80,
    ("table1-rotation", "prosac"): 700,
    ("table1-scale", "prosac"): 350,
}
DETECTORS = ("surf", "sift")
ESTIMATORS = ("prosac", "ransac", "opencv-prosac", "opencv-ransac", "opencv-magsac")


@dataclass(frozen=True, kw_only=True)
class ServoRow(RunRow):
    """One scenario × detector × estimator: the run's row, and its speed (ms per iteration
    of the servo loop) and the largest |component| it commanded."""

    scenario: str
    detector: str
    estimator: str
    ms_per_iteration: float | None = None
    max_velocity: tuple[float, ...] = ()


def run_combination(scenario: str, detector: str, estimator: str, folder: Path) -> ServoRow:
    """One lockstep run; the row of the JSON table."""
    opts = RunOptions(
        scenario=scenario,
        record=str(folder / f"{Path(scenario).stem}-{detector}-{estimator}.rrd"),
        robot=f"bench-{detector}-{estimator}".replace("_", "-"),
        endpoint=free_endpoint(),
        overrides=[f'features.detector="{detector}"', f'features.estimator="{estimator}"'],
        quiet_services=True,
    )
    name: dict[str, Any] = {
        "scenario": Path(scenario).stem,
        "detector": detector,
        "estimator": estimator,
    }
    try:
        result = run(opts, out=io.StringIO())
    except (RunFailed, SupervisorError) as exc:
        return ServoRow(**name, **RunRow.stack_failure(str(exc)))
    rate = result.iterations_per_s
    return ServoRow(
        **name,
        **RunRow.outcome(result.summary, result.mismatches),
        ms_per_iteration=1e3 / rate if rate else None,
        max_velocity=tuple(float(v) for v in result.max_velocity),
    )


def cmd_servo(args: argparse.Namespace) -> int:
    scenarios = PAPER_SCENARIOS if args.scenarios == "paper" else tuple(args.scenarios.split(","))
    for name in scenarios:
        load_scenario(name)  # a bad name fails before anything runs (ConfigError → exit 2)
    detectors = tuple(args.detectors)
    estimators = tuple(args.estimators)
    rows: list[ServoRow] = []
    partial = keep_on_interrupt(args.json, lambda: {"benchmark": "servo", "rows": rows})
    with partial, tempfile.TemporaryDirectory(prefix="vservo-bench-servo-") as tmp:
        for sc in scenarios:
            for det in detectors:
                for est in estimators:
                    row = run_combination(sc, det, est, Path(tmp))
                    rows.append(row)
                    print(
                        f"  {row.scenario:<18} {det:<5} {est:<14} "
                        f"{'converged' if row.converged else 'NOT converged':<14} "
                        f"{fmt(row.iterations, 'd')} iterations",
                        flush=True,
                    )
    sc0 = load_scenario(scenarios[0])
    c, rb = sc0.control, sc0.robot
    print(
        f"\nλ = {c.gain:g} ({c.gain_mode}), |v| ≤ {rb.max_linear_mps} m/s, "
        f"|ω| ≤ {rb.max_angular_rps} rad/s, {sc0.run.dt_s} s per tick, converged under "
        f"{c.convergence_px} px for {c.convergence_frames} frames"
    )
    print(
        f"{'scenario':<18}{'detector':<9}{'estimator':<15}{'conv.':<6}{'iter.':>6}{'paper':>7}"
        f"{'feat. px':>9}{'ΔTx cm':>8}{'ΔTz cm':>8}{'Δθ rad':>9}{'mism.':>7}{'ms/it':>7}"
    )
    for r in rows:
        pe = r.final_pose_error.cells() if r.final_pose_error is not None else {}
        paper = PAPER_ITERATIONS.get((r.scenario, r.estimator)) if r.detector == "surf" else None
        print(
            f"{r.scenario:<18}{r.detector:<9}{r.estimator:<15}"
            f"{'yes' if r.converged else 'no':<6}{fmt(r.iterations, 'd'):>6}"
            f"{fmt(paper, 'd'):>7}{fmt(r.final_feature_error_px, '.2f'):>9}"
            f"{fmt(pe.get('x_cm'), '+.2f'):>8}{fmt(pe.get('z_cm'), '+.2f'):>8}"
            f"{fmt(pe.get('theta_rad'), '+.4f'):>9}{fmt(r.mismatches, 'd'):>7}"
            f"{fmt(r.ms_per_iteration, '.1f'):>7}"
        )
    papers = {f"{k[0]}/{k[1]}": v for k, v in PAPER_ITERATIONS.items()}
    out = {
        "benchmark": "servo",
        "machine": machine_info(),
        "rows": rows,
        "paper_iterations": papers,
    }
    write_json(args.json, out)
    return 0


def add_parser(bsub: Any) -> None:
    p = bsub.add_parser("servo", help="the paper's scenarios for every detector × estimator")
    p.add_argument("--scenarios", default="paper", help="'paper' or NAME,NAME,… (or TOML paths)")
    p.add_argument(
        "--detectors", nargs="+", default=list(DETECTORS), choices=("surf", "sift", "orb")
    )
    p.add_argument("--estimators", nargs="+", default=list(ESTIMATORS), choices=ESTIMATORS)
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_servo)
