"""``vservo bench campaign``: Monte Carlo over initial poses and perturbations, per
controller configuration.

Trial k draws, from ``numpy.random.default_rng([seed, k])``: the start (lateral ±25 cm,
depth −50…+20 cm, heading ±0.3 rad — the paper's ranges; for the arm, from
``default_rng([seed, k, 1])``, the start camera within ±15 cm of the goal camera along each of
its axes and turned up to 20° about a uniformly random axis), illumination ×0.5–×1.5, with
probability ½ an occlusion of up to 30 % of the target, camera noise σ 0–4 grey levels, blur
σ 0–1.5 px, and a target texture among real photographs (the packaged astronaut and four
scikit-image photos). Every configuration runs the same trials, each a lockstep
``vservo run`` in its own Zenoh namespace and port, ``--workers`` at a time.

Failure causes: ``lost`` (the target was lost on the last frame), ``not-converged`` (the
iteration limit came first), ``stack`` (the stack failed or stalled).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import dataclasses
import io
import json
import math
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from deploy.bench.common import fmt, free_endpoint, machine_info
from deploy.catalogue import load_scenario
from deploy.interrupt import (
    EXIT_INTERRUPTED,
    Progress,
    exit_interrupted,
    exit_quietly_on_interrupt,
)
from deploy.output import write_json
from shared.config import ConfigError, to_toml
from shared.geometry.frames import homogeneous, pose_vector, target_frame, thetau_rotation

BASE_SCENARIO = "paper-exp1"
ARM_SCENARIO = "arm-visp-tutorial"
PHOTOS = ("coffee", "chelsea", "rocket", "camera")
# Controller choices, as scenario overrides of the product's defaults
# ("default": adaptive gain, transferred features, L̂ at the desired pose, no weighting).
# "paper" is the paper's law; each other entry changes one choice of the paper's law, so
# that every choice is compared against the same reference (M-estimator weights apply to
# stacked inliers only).
PAPER = ['control.features="inliers"', 'control.gain_mode="constant"']
CONFIGURATIONS: dict[str, list[str]] = {
    "default": [],
    "paper": PAPER,
    "transferred": [*PAPER, 'control.features="transferred"'],
    "huber": [*PAPER, 'control.weighting="huber"'],
    "tukey": [*PAPER, 'control.weighting="tukey"'],
    "L-current": [*PAPER, 'control.interaction="current"'],
    "L-mean": [*PAPER, 'control.interaction="mean"'],
    "adaptive-gain": [*PAPER, 'control.gain_mode="adaptive"'],
    # A differential-drive robot, camera 10 cm ahead of the wheel axis: its own law (the
    # default for a unicycle), and the IBVS law through the robot Jacobian for comparison.
    "unicycle": ['robot.model="unicycle"', "robot.camera_offset_m=0.1"],
    "unicycle-ibvs": [
        *PAPER,
        'robot.model="unicycle"',
        "robot.camera_offset_m=0.1",
        'control.law="ibvs"',
    ],
    # A Franka Panda with the camera on its flange (6-DOF law), on its own trials: starts
    # around ViSP's tutorial goal, the same perturbations and textures as the planar trials.
    "arm": [],
}
ARM_CONFIGURATIONS = frozenset({"arm"})


def textures(folder: Path) -> list[str]:
    """Absolute paths of the campaign's target textures (written once into ``folder``)."""
    import cv2

    out = ["astronaut.png"]
    try:
        import skimage.data
    except ImportError:
        print("scikit-image missing: the campaign uses the astronaut texture only", file=sys.stderr)
        return out
    for name in PHOTOS:
        path = folder / f"{name}.png"
        if not path.exists():
            img = getattr(skimage.data, name)()
            if img.ndim == 2:
                img = np.dstack([img] * 3)
            cv2.imwrite(str(path), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        out.append(str(path.resolve()))  # absolute: the trial files live elsewhere
    return out


def arm_start(seed: int, k: int, distance_m: float) -> tuple[float, ...]:
    """cMo (tx, ty, tz m, θu deg) of trial k's arm start: the camera displaced by up to
    ±15 cm along each axis of the goal camera cd and turned by up to 20° about a uniformly
    random axis, cMo = (cdTc)⁻¹·cdMo with cdMo = (0, 0, ``distance_m``, 0, 0, 0)."""
    g = np.random.default_rng([seed, k, 1])
    t = g.uniform(-0.15, 0.15, 3)
    axis = g.normal(size=3)
    thetau = axis / np.linalg.norm(axis) * math.radians(g.uniform(0.0, 20.0))
    cdTc = homogeneous(thetau_rotation(thetau), t)
    cMo = pose_vector(np.linalg.inv(cdTc) @ target_frame(np.eye(4), distance_m))
    return (*(float(v) for v in cMo[:3]), *(float(math.degrees(v)) for v in cMo[3:]))


def trial_scenario(
    seed: int, k: int, texture_list: list[str], max_iterations: int, arm: bool = False
) -> str:
    """Scenario TOML of trial k: the same perturbations and texture for every configuration,
    the start of a planar robot or (``arm``) of an arm."""
    g = np.random.default_rng([seed, k])
    sc = load_scenario(ARM_SCENARIO if arm else BASE_SCENARIO)
    x, z, th = g.uniform(-0.25, 0.25), g.uniform(-0.5, 0.2), g.uniform(-0.3, 0.3)
    if arm:
        start = dataclasses.replace(sc.start, cMo=arm_start(seed, k, sc.target.distance_m))
    else:
        start = dataclasses.replace(sc.start, x_m=float(x), z_m=float(z), theta_rad=float(th))
    occlusions: tuple[tuple[float, float, float, float], ...] = ()
    if g.random() < 0.5:
        # The desired view of the target spans about u, v ∈ [0.125, 0.875]: a rectangle of up
        # to 30 % of that area, somewhere inside it.
        area = g.uniform(0.05, 0.3) * 0.75 * 0.75
        aspect = g.uniform(0.5, 2.0)
        w, h = min(0.75, math.sqrt(area * aspect)), min(0.75, math.sqrt(area / aspect))
        u0, v0 = g.uniform(0.125, 0.875 - w), g.uniform(0.125, 0.875 - h)
        occlusions = ((float(u0), float(v0), float(u0 + w), float(v0 + h)),)
    sc = dataclasses.replace(
        sc,
        name=f"campaign-{seed}-{k}",
        seed=int(seed * 1000 + k),
        start=start,
        target=dataclasses.replace(
            sc.target, texture=texture_list[int(g.integers(len(texture_list)))]
        ),
        perturbations=dataclasses.replace(
            sc.perturbations,
            illumination=float(g.uniform(0.5, 1.5)),
            noise_sigma=float(g.uniform(0.0, 4.0)),
            blur_sigma_px=float(g.uniform(0.0, 1.5)),
            occlusions=occlusions,
        ),
        run=dataclasses.replace(sc.run, max_iterations=max_iterations),
        recording=dataclasses.replace(sc.recording, images="jpeg", jpeg_quality=80),
    )
    return to_toml(sc)


def run_trial(job: dict[str, Any]) -> dict[str, Any]:
    """One trial of one configuration, in this process: its stack runs under a supervisor
    here, its services' log lines go to ``trial-K-CONFIG.log`` beside the recording."""
    from deploy.runner import RunFailed, RunOptions, run
    from deploy.supervisor import SupervisorError

    row = _row(job)
    opts = RunOptions(
        scenario=str(
            _trial_file(Path(job["folder"]), job["trial"], job["config"] in ARM_CONFIGURATIONS)
        ),
        record=row["recording"],
        robot=f"camp{job['trial']}x{job['config_index']}",
        endpoint=free_endpoint(),
        overrides=job["overrides"],
        quiet_services=True,
        service_log=row["log"],
    )
    try:
        r = run(opts, out=io.StringIO())
    except (RunFailed, SupervisorError, ConfigError) as exc:
        return {**row, "converged": False, "cause": "stack", "iterations": None, "error": str(exc)}
    s = r.summary
    cause = None
    if not s["converged"]:
        cause = "lost" if s["final_feature_error_px"] is None else "not-converged"
    return {
        **row,
        "converged": s["converged"],
        "cause": cause,
        "iterations": s["iterations"],
        "final_feature_error_px": s["final_feature_error_px"],
        "final_pose_error": s["final_pose_error"],
        "lost_frames": s["lost_frames"],
        "path_length_m": s["path_length_m"],
        "straight_line_m": s["straight_line_m"],
        "min_target_in_view": s["min_target_in_view"],
        "joint_limit_margin_rad": s["joint_limit_margin_rad"],
        "mismatches": r.mismatches,
    }


def _trial_file(folder: Path, k: int, arm: bool) -> Path:
    """Trial k's scenario file: one per trial for the planar robots, one for the arm."""
    return folder / (f"trial-{k}-arm.toml" if arm else f"trial-{k}.toml")


def _row(job: dict[str, Any]) -> dict[str, Any]:
    """The fields of a trial's row that are known before it runs: which trial, and where
    its recording and its services' log go."""
    record = Path(job["folder"]) / f"trial-{job['trial']}-{job['config']}.rrd"
    return {
        "trial": job["trial"],
        "config": job["config"],
        "recording": str(record),
        "log": str(record.with_suffix(".log")),
    }


class Trials:
    """Runs trials, ``workers`` at a time, each as its own process (``python -m
    deploy.bench.campaign JOB``): a trial that crashes or is interrupted takes nothing else with
    it. ``interrupt`` stops the running ones the way Ctrl-C stops ``vservo run`` (each stops
    its stack) and starts no more."""

    def __init__(self, workers: int) -> None:
        self.pool = cf.ThreadPoolExecutor(max_workers=workers, thread_name_prefix="trial")
        self._running: set[subprocess.Popen[str]] = set()
        self._lock = threading.Lock()
        self._stopping = False

    def submit(self, job: dict[str, Any]) -> cf.Future[dict[str, Any] | None]:
        return self.pool.submit(self._run, job)

    def _run(self, job: dict[str, Any]) -> dict[str, Any] | None:
        with self._lock:
            if self._stopping:
                return None
            proc = subprocess.Popen(
                [sys.executable, "-m", "deploy.bench.campaign", json.dumps(job)],
                stdin=subprocess.DEVNULL,
                stdout=subprocess.PIPE,
                stderr=subprocess.PIPE,
                text=True,
            )
            self._running.add(proc)
        try:
            stdout, stderr = proc.communicate()
        finally:
            with self._lock:
                self._running.discard(proc)
        if proc.returncode == EXIT_INTERRUPTED or self._stopping:
            return None
        lines = stdout.strip().splitlines()
        try:
            row: dict[str, Any] = json.loads(lines[-1])
            return row
        except (IndexError, json.JSONDecodeError):
            return {
                **_row(job),
                "converged": False,
                "cause": "stack",
                "iterations": None,
                "error": f"the trial process ended with code {proc.returncode}: "
                + (stderr.strip().splitlines() or ["(no output)"])[-1],
            }

    def interrupt(self, timeout: float = 10.0) -> None:
        with self._lock:
            self._stopping = True
            running = list(self._running)
        for proc in running:
            if proc.poll() is None:
                proc.send_signal(signal.SIGINT)
        deadline = time.monotonic() + timeout
        for proc in running:
            try:
                proc.wait(timeout=max(0.1, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                proc.kill()
        self.pool.shutdown(wait=True, cancel_futures=True)


def _median(values: list[float]) -> float | None:
    return float(np.median(values)) if values else None


def _pose_medians(ran: list[dict[str, Any]]) -> dict[str, float | None]:
    """Median final pose errors: |ΔTx|, |ΔTz| (cm) and |Δθy| (rad) of planar robots; the
    translation's length (mm) and the rotation's angle (deg) of an arm."""
    errors = [r["final_pose_error"] for r in ran]
    if errors and "translation_m" in errors[0]:
        return {
            "translation_mm": _median([e["translation_m"] * 1000 for e in errors]),
            "rotation_deg": _median([math.degrees(e["rotation_rad"]) for e in errors]),
        }
    return {
        "x_cm": _median([abs(e["x_m"]) * 100 for e in errors]),
        "z_cm": _median([abs(e["z_m"]) * 100 for e in errors]),
        "theta_rad": _median([abs(e["theta_rad"]) for e in errors]),
    }


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Success, iterations (of the converged trials), failure causes and, over the trials that
    ran: the final pose error (``_pose_medians``), the path length
    against the straight line to the goal (median ratio), the smallest share of the target
    that stayed in view, how many trials lost the target on some frame, and (an arm) how close
    any joint came to its limits."""
    ok = [r for r in rows if r["converged"]]
    its = np.array([r["iterations"] for r in ok], dtype=float)
    causes: dict[str, int] = {}
    for r in rows:
        if not r["converged"]:
            causes[r["cause"]] = causes.get(r["cause"], 0) + 1
    ran = [r for r in rows if r.get("final_pose_error")]
    ratio = [r["path_length_m"] / r["straight_line_m"] for r in ran if r["straight_line_m"] > 0]
    in_view = [r["min_target_in_view"] for r in ran if r["min_target_in_view"] is not None]
    margins = [
        r["joint_limit_margin_rad"] for r in ran if r.get("joint_limit_margin_rad") is not None
    ]
    return {
        "success_rate": len(ok) / len(rows) if rows else 0.0,
        "iterations": {
            "median": float(np.median(its)) if len(its) else None,
            "p90": float(np.percentile(its, 90)) if len(its) else None,
            "max": float(its.max()) if len(its) else None,
        },
        "failures": causes,
        "final_pose_error": _pose_medians(ran),
        "path_ratio": _median(ratio),
        "min_target_in_view": min(in_view) if in_view else None,
        "joint_limit_margin_rad": min(margins) if margins else None,  # an arm's, least
        "trials_with_lost_frames": sum(1 for r in ran if r["lost_frames"]),
        "trials": sorted(rows, key=lambda r: r["trial"]),
    }


def _print_table(configs: dict[str, dict[str, Any]]) -> None:
    """One row per configuration; the final pose error in the planar robots' columns or the
    arm's (|Δt| mm, |θu| °), "–" in the others."""
    print(
        f"\n{'configuration':<15}{'success':>9}{'median it.':>12}{'p90 it.':>9}"
        f"{'|ΔTx| cm':>10}{'|ΔTz| cm':>10}{'|Δθy| rad':>11}{'|Δt| mm':>9}{'|θu| °':>8}"
        f"{'path/line':>11}{'in view':>9}{'lost':>6}  failures"
    )
    for n, c in configs.items():
        it, pe = c["iterations"], c["final_pose_error"]
        fails = ", ".join(f"{k} {v}" for k, v in sorted(c["failures"].items())) or "none"
        print(
            f"{n:<15}{100 * c['success_rate']:>8.1f}%{fmt(it['median'], '.0f'):>12}"
            f"{fmt(it['p90'], '.0f'):>9}{fmt(pe.get('x_cm'), '.2f'):>10}"
            f"{fmt(pe.get('z_cm'), '.2f'):>10}{fmt(pe.get('theta_rad'), '.4f'):>11}"
            f"{fmt(pe.get('translation_mm'), '.2f'):>9}{fmt(pe.get('rotation_deg'), '.3f'):>8}"
            f"{fmt(c['path_ratio'], '.2f'):>11}{fmt(c['min_target_in_view'], '.0%'):>9}"
            f"{c['trials_with_lost_frames']:>6}  {fails}"
        )
    for n, c in configs.items():
        if c["joint_limit_margin_rad"] is not None:
            print(f"{n}: every joint stayed at least {c['joint_limit_margin_rad']:.3f} rad inside "
                  "its limits, on every frame of every trial")  # fmt: skip


def cmd_campaign(args: argparse.Namespace) -> int:
    names = list(CONFIGURATIONS) if args.configs == "all" else args.configs.split(",")
    if args.workers < 1 or args.trials < 1:
        raise ConfigError("--workers and --trials must be at least 1")
    unknown = sorted(set(names) - set(CONFIGURATIONS))
    if unknown:
        raise ConfigError(
            f"unknown configuration(s) {unknown} (known: {', '.join(CONFIGURATIONS)}, all)"
        )
    out_dir = Path(args.out or Path("runs") / f"campaign-{args.seed}")
    taken = sorted(out_dir.glob("trial-*.rrd")) + sorted(out_dir.glob("trial-*.log"))
    if taken:
        raise ConfigError(
            f"{out_dir} already holds a campaign's results ({taken[0].name} and "
            f"{len(taken) - 1} more): choose another folder with --out, or remove it"
        )
    out_dir.mkdir(parents=True, exist_ok=True)
    tex = textures(out_dir)
    for k in range(args.trials):
        for arm in sorted({n in ARM_CONFIGURATIONS for n in names}):
            _trial_file(out_dir, k, arm).write_text(
                trial_scenario(args.seed, k, tex, args.max_iterations, arm), encoding="utf-8"
            )
    jobs = [
        {"folder": str(out_dir), "trial": k, "config": name, "config_index": i,
         "overrides": CONFIGURATIONS[name]}
        for i, name in enumerate(names)
        for k in range(args.trials)
    ]  # fmt: skip
    print(
        f"campaign: {args.trials} trials × {len(names)} configuration(s), seed {args.seed}, "
        f"{args.workers} worker(s); scenarios and recordings in {out_dir}",
        flush=True,
    )
    rows: list[dict[str, Any]] = []
    trials = Trials(args.workers)
    interrupted = False
    with Progress(len(jobs), "run") as progress:
        try:
            for fut in cf.as_completed([trials.submit(j) for j in jobs]):
                row = fut.result()
                if row is not None:
                    rows.append(row)
                    progress.advance()
        except KeyboardInterrupt:
            interrupted = True
            trials.interrupt()
    trials.pool.shutdown(wait=True)
    if args.keep == "failures":
        for r in rows:
            if r["converged"]:
                Path(r["recording"]).unlink(missing_ok=True)
                Path(r["log"]).unlink(missing_ok=True)
                r["recording"] = r["log"] = None
    configs = {n: summarise([r for r in rows if r["config"] == n]) for n in names}
    _print_table(configs)
    for r in sorted(rows, key=lambda r: (r["config"], r["trial"])):
        if r["cause"] == "stack":  # the stack itself failed: say where to look
            print(f"\ntrial {r['trial']} {r['config']}: {r['error']}\n  services' log: {r['log']}")
    result = {
        "benchmark": "campaign",
        "machine": machine_info(),
        "trials": args.trials,
        "seed": args.seed,
        "runs_done": len(rows),
        "runs_planned": len(jobs),
        "interrupted": interrupted,
        "success_rate": configs[names[0]]["success_rate"],
        "configurations": configs,
    }
    write_json(args.json, result)
    if interrupted:
        print(
            f"vservo bench campaign: interrupted after {len(rows)} of {len(jobs)} runs; every "
            "trial's stack is stopped"
            + (f", the runs done are in {args.json}" if args.json else ""),
            file=sys.stderr,
        )
        exit_interrupted()
    return 0


def add_parser(bsub: Any) -> None:
    p = bsub.add_parser(
        "campaign", help="Monte Carlo over poses and perturbations, per configuration"
    )
    p.add_argument("--trials", type=int, default=200)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument(
        "--workers",
        type=int,
        default=os.cpu_count() or 1,
        help="trials at once (default: the number of cores)",
    )
    p.add_argument(
        "--configs",
        default="default",
        help=f"comma list of {', '.join(CONFIGURATIONS)}, or all (default: default)",
    )
    p.add_argument("--max-iterations", type=int, default=300)
    p.add_argument("--keep", choices=("failures", "all"), default="failures",
                   help="which recordings to keep (JPEG frames)")  # fmt: skip
    p.add_argument("--out", default=None, help="folder for trial scenarios and recordings")
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_campaign)


if __name__ == "__main__":  # one trial: the job as JSON in, its row as JSON out
    with exit_quietly_on_interrupt():
        print(json.dumps(run_trial(json.loads(sys.argv[1]))), flush=True)
