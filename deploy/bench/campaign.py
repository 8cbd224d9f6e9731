"""``vservo bench campaign``: Monte Carlo over initial poses and perturbations, per
controller configuration.

Trial k draws, from ``numpy.random.default_rng([seed, k])``: the start (lateral ±25 cm,
depth −50…+20 cm, heading ±0.3 rad — the paper's ranges; for the arm, from
``default_rng([seed, k, 1])``, the start camera within ±15 cm of the goal camera along each of
its axes and turned up to 20° about a uniformly random axis), illumination ×0.5–×1.5, with
probability ½ an occlusion of up to 30 % of the target, camera noise σ 0–4 grey levels, blur
σ 0–1.5 px, and a target texture among real photographs (the packaged astronaut and four
scikit-image photos). Every configuration runs the same trials, each a lockstep
``vservo run`` in its own Zenoh namespace and port. Lockstep runs are deterministic, so a run
gives the same result wherever it runs.

Every run is a task of a Dask cluster (``distributed``): by default one in this process,
``--workers`` runs at a time; with ``--scheduler`` an existing cluster's, one run per worker
thread. Each worker thread keeps a stack of its own (a trial server: ``python -m
deploy.bench.campaign --serve``) that serves its runs one after another as episodes of one
supervisor (``deploy.supervisor``), without starting its processes again; a stack that
failed is replaced by a fresh one. A worker that dies takes its stacks with it, and the
scheduler runs its runs again elsewhere. Each run's result is written atomically as
``trial-K-CONFIG.json`` in the campaign's folder, so ``--resume`` continues a campaign stopped
at any moment without doing a run twice or losing one.

Failure causes: ``lost`` (the target was lost on the last frame), ``not-converged`` (the
iteration limit came first), ``wandering``, ``diverging`` or ``no-progress`` (a bound of the
run stopped servoing: ``shared.control.safety``), ``stack`` (the stack failed or stalled).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import io
import json
import logging
import math
import os
import select
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import uuid
from collections.abc import Iterator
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
from deploy.output import write_atomic, write_json
from shared.config import ConfigError, to_toml
from shared.geometry.frames import homogeneous, pose_vector, target_frame, thetau_rotation
from shared.runtime import die_with_parent

BASE_SCENARIO = "paper-exp1"
ARM_SCENARIO = "arm-visp-tutorial"
PHOTOS = ("coffee", "chelsea", "rocket", "camera")
# Controller choices, as scenario overrides of the product's defaults
# ("default": adaptive gain, transferred features, L̂ at the desired pose, no weighting).
# "paper" is the paper's law; each other entry changes one choice of the paper's law, so
# that every choice is compared against the same reference (M-estimator weights apply to
# stacked inliers only).
PAPER = ['control.features="inliers"', 'control.gain_mode="constant"']
WIDE_ANGLE = "[-0.25, 0.0, 0.0, 0.0, 0.0]"  # plumb_bob: a wide-angle webcam's k1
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
    # The default law in a cluttered room: walls, furniture and distractor posters around
    # and behind the target (shared.sim.room), outliers from the background and a second plane.
    "cluttered": ['world.room="cluttered"'],
    "unicycle-ibvs": [
        *PAPER,
        'robot.model="unicycle"',
        "robot.camera_offset_m=0.1",
        'control.law="ibvs"',
    ],
    # A wide-angle lens (k1 = −0.25): the pipeline undistorts the points through the camera's
    # calibration ("lens"), or the camera has the lens and no calibration says so
    # ("lens-uncorrected": the points stay where the lens put them); the same on the unicycle.
    "lens": [f"camera.distortion={WIDE_ANGLE}"],
    "lens-uncorrected": [f"perturbations.distortion={WIDE_ANGLE}"],
    "unicycle-lens": [
        'robot.model="unicycle"',
        "robot.camera_offset_m=0.1",
        f"camera.distortion={WIDE_ANGLE}",
    ],  # fmt: skip
    "unicycle-lens-uncorrected": [
        'robot.model="unicycle"',
        "robot.camera_offset_m=0.1",
        f"perturbations.distortion={WIDE_ANGLE}",
    ],  # fmt: skip
    # A Franka Panda with the camera on its flange (6-DOF law), on its own trials: starts
    # around ViSP's tutorial goal, the same perturbations and textures as the planar trials.
    "arm": [],
}
ARM_CONFIGURATIONS = frozenset({"arm"})


def textures(folder: Path) -> list[str]:
    """The campaign's target textures, as a trial's scenario names them: the packaged
    astronaut and four scikit-image photographs, written into ``folder`` (atomically, once),
    beside the trial scenarios that name them, so that a campaign's folder is complete."""
    import cv2
    import skimage.data

    for name in PHOTOS:
        path = folder / f"{name}.png"
        if not path.exists():
            img = getattr(skimage.data, name)()
            if img.ndim == 2:
                img = np.dstack([img] * 3)
            ok, png = cv2.imencode(".png", cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
            write_atomic(path, png.tobytes())
    return ["astronaut.png", *(f"{name}.png" for name in PHOTOS)]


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


IDLE_S = 120.0  # a trial server given no trial for this long stops its stack and ends


def serve_trials() -> None:
    """The trial server (``python -m deploy.bench.campaign --serve``): one trial's description
    as a JSON line in, its row as a JSON line out, each run an episode of the same stack (its
    own robot name and Zenoh port on this host). A run whose stack failed stopped it; the next
    run starts a fresh one. Ends, stopping its stack, at the end of its input or after
    ``IDLE_S`` without a trial."""
    from deploy.supervisor import Supervisor

    supervisor: Supervisor | None = None
    try:
        while select.select([sys.stdin], [], [], IDLE_S)[0]:
            line = sys.stdin.readline()
            if not line:
                break
            trial = json.loads(line)
            if supervisor is None or supervisor.failure or supervisor.stopped:
                supervisor = Supervisor(trial["scenario"], robot=f"camp{os.getpid()}",
                                        endpoint=free_endpoint(), overrides=trial["overrides"],
                                        log=lambda _line: None)  # fmt: skip
            print(json.dumps(run_trial(trial, supervisor)), flush=True)
    finally:
        if supervisor is not None:
            supervisor.stop()


def run_trial(trial: dict[str, Any], supervisor: Any) -> dict[str, Any]:
    """One trial of one configuration, as the next episode of ``supervisor``'s stack: its
    recording and its services' log go where ``trial`` says. Returns the trial's row."""
    from deploy.runner import RunFailed, RunOptions, run
    from deploy.supervisor import SupervisorError

    row = {"trial": trial["trial"], "config": trial["config"]}
    opts = RunOptions(
        scenario=trial["scenario"],
        record=trial["record"],
        overrides=trial["overrides"],
        quiet_services=True,
        service_log=trial["log"],
    )
    try:
        r = run(opts, out=io.StringIO(), supervisor=supervisor)
    except (RunFailed, SupervisorError, ConfigError) as exc:
        return {**row, "converged": False, "cause": "stack", "iterations": None, "error": str(exc)}
    s = r.summary
    cause = None
    if s["stopped"]:  # a bound stopped it: "wandering: the camera has …" → "wandering"
        cause = s["stopped"].split(":", 1)[0].replace(" ", "-")
    elif not s["converged"]:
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
        "inlier_ratio": s["inlier_ratio"],
        "inlier_ratio_min": s["inlier_ratio_min"],
        "joint_limit_margin_rad": s["joint_limit_margin_rad"],
        "mismatches": r.mismatches,
        "episode": supervisor.episode,  # the run's place on its stack (1: a fresh stack)
    }


def _trial_file(k: int, arm: bool) -> str:
    """Trial k's scenario file: one per trial for the planar robots, one for the arm."""
    return f"trial-{k}-arm.toml" if arm else f"trial-{k}.toml"


def _stem(k: int, config: str) -> str:
    """The name shared by a run's recording, its services' log and its result."""
    return f"trial-{k}-{config}"


POLL_S = 1.0  # how often a running trial's task looks whether the campaign was interrupted


class TrialServer:
    """A trial server process (``serve_trials``) of one worker thread: started by that thread,
    it dies with it (parent-death signal), so a killed worker leaves no stack behind."""

    _local = threading.local()
    _all: set[TrialServer] = set()
    _lock = threading.Lock()

    def __init__(self) -> None:
        from deploy.supervisor import SERVICE_ENV  # the server hosts its stack's network

        self._stderr = tempfile.TemporaryFile("w+", encoding="utf-8")  # never a full pipe
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "deploy.bench.campaign", "--serve"],
            stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=self._stderr, text=True,
            env={**SERVICE_ENV, **os.environ},
        )  # fmt: skip
        self.busy = False
        with self._lock:
            self._all.add(self)

    @classmethod
    def of_this_thread(cls) -> TrialServer:
        """This worker thread's server, started if it has none or the one it had ended."""
        server: TrialServer | None = getattr(cls._local, "server", None)
        if server is None or server.proc.poll() is not None:
            server = cls._local.server = cls()
        return server

    def run(self, trial: dict[str, Any], interrupted: Any) -> tuple[str | None, str]:
        """Trial ``trial`` on this server: its row's JSON line, or None if the server ended
        first (and what it said on stderr). ``interrupted.is_set()`` (asked every ``POLL_S``)
        interrupts it: SIGINT, which stops its stack."""
        assert self.proc.stdin is not None and self.proc.stdout is not None
        self.busy = True
        try:
            try:
                self.proc.stdin.write(json.dumps(trial) + "\n")
                self.proc.stdin.flush()
            except BrokenPipeError:
                pass
            while self.proc.poll() is None or select.select([self.proc.stdout], [], [], 0)[0]:
                if select.select([self.proc.stdout], [], [], POLL_S)[0]:
                    line = self.proc.stdout.readline()
                    if line:
                        return line, ""
                    break
                if interrupted.is_set():  # as Ctrl-C stops a run: it stops its stack
                    self.proc.send_signal(signal.SIGINT)
            self.close()
            self._stderr.seek(0)
            said = self._stderr.read()
            self._stderr.close()
            return None, said
        finally:
            self.busy = False

    def close(self) -> None:
        """End the server: its input closed, it stops its stack; killed if it takes long."""
        with self._lock:
            self._all.discard(self)
        if self.proc.stdin is not None and not self.proc.stdin.closed:
            with contextlib.suppress(OSError):
                self.proc.stdin.close()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()

    @classmethod
    def close_idle(cls) -> None:
        """End every server of this process that runs no trial now (at the end of a
        campaign, on each worker; another campaign's runs on the same workers go on)."""
        with cls._lock:
            servers = [server for server in cls._all if not server.busy]
        for server in servers:
            server.close()


def campaign_task(job: dict[str, Any], stop: str) -> dict[str, Any] | None:
    """One run, as a Dask task: on whichever worker the scheduler chose, the trial runs as a
    process of its own (it dies with this worker: a killed worker leaves no stack behind), in
    a private folder, with a Zenoh network of its own on this host.

    With ``job["folder"]`` (a folder every worker can write, at the same path), the files the
    run keeps (``job["keep"]``: its recording and log, all or those of failures) are moved
    there and its result written there atomically, as ``trial-K-CONFIG.json``, before the
    task returns: a client that dies loses nothing a worker finished. Without it, the task
    returns those files' bytes in the row (``files``) and the client writes them.
    Returns the row, with file names relative to the campaign's folder; None if the campaign
    was interrupted (the Dask event named ``stop``) before the run ended."""
    from distributed import Event

    interrupted = Event(stop)
    if interrupted.is_set():  # the campaign was interrupted before this run began
        return None
    stem = _stem(job["trial"], job["config"])
    folder = Path(job["folder"]) if job["folder"] else None
    work = Path(tempfile.mkdtemp(prefix=f"{stem}.", dir=_running(folder) if folder else None))
    try:
        if folder is None:  # the scenario and its textures, on this host
            textures(work)
            (work / job["scenario_file"]).write_text(job["scenario"], encoding="utf-8")
        trial = {
            "trial": job["trial"],
            "config": job["config"],
            "scenario": str((folder or work) / job["scenario_file"]),
            "record": str(work / f"{stem}.rrd"),
            "log": str(work / f"{stem}.log"),
            "overrides": job["overrides"],
        }
        server = TrialServer.of_this_thread()
        line, said = server.run(trial, interrupted)
        if line is None and server.proc.returncode == EXIT_INTERRUPTED:
            return None  # stopped before its end: nothing to keep
        row = _trial_row(job, server.proc.returncode, line, said)
        keep = not row["converged"] or job["keep"] == "all"
        kept = [name for name in (f"{stem}.rrd", f"{stem}.log") if keep and (work / name).exists()]
        row["recording"] = f"{stem}.rrd" if f"{stem}.rrd" in kept else None
        row["log"] = f"{stem}.log" if f"{stem}.log" in kept else None
        if folder is None:
            row["files"] = {name: (work / name).read_bytes() for name in kept}
            return row
        for name in kept:
            os.replace(work / name, folder / name)
        write_json(folder / f"{stem}.json", row, say=False)
        return row
    finally:
        shutil.rmtree(work, ignore_errors=True)


def _running(folder: Path) -> Path:
    """Where the runs in progress of a campaign in ``folder`` keep their files."""
    path = folder / ".running"
    path.mkdir(parents=True, exist_ok=True)
    return path


def _trial_row(
    job: dict[str, Any], code: int | None, line: str | None, stderr: str
) -> dict[str, Any]:
    """The row a trial server printed, or (it printed none) a stack failure saying how the
    server ended."""
    try:
        row: dict[str, Any] = json.loads(line or "")
        return row
    except json.JSONDecodeError:
        said = (stderr.strip().splitlines() or ["(no output)"])[-1]
        return _stack_failure(job, f"the trial server ended with code {code}: {said}")


def _stack_failure(job: dict[str, Any], error: str) -> dict[str, Any]:
    """The row of a run whose stack did not run to its end."""
    return {"trial": job["trial"], "config": job["config"], "converged": False, "cause": "stack",
            "iterations": None, "recording": None, "log": None, "error": error}  # fmt: skip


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
    inliers = [r["inlier_ratio"] for r in ran if r.get("inlier_ratio") is not None]
    least = [r["inlier_ratio_min"] for r in ran if r.get("inlier_ratio_min") is not None]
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
        "inlier_ratio": _median(inliers),  # median over trials of each trial's median
        "inlier_ratio_min": min(least) if least else None,  # the least on any frame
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
        f"{'path/line':>11}{'in view':>9}{'inliers':>9}{'lost':>6}  failures"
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
            f"{fmt(c['inlier_ratio'], '.0%'):>9}"
            f"{c['trials_with_lost_frames']:>6}  {fails}"
        )
    for n, c in configs.items():
        if c["joint_limit_margin_rad"] is not None:
            print(f"{n}: every joint stayed at least {c['joint_limit_margin_rad']:.3f} rad inside "
                  "its limits, on every frame of every trial")  # fmt: skip


MANIFEST = "campaign.json"  # what a campaign's folder holds results of: seed, limits, keep
INTERRUPT_WAIT_S = 30.0  # how long an interrupted campaign waits for its runs to stop


def _manifest(args: argparse.Namespace) -> dict[str, Any]:
    return {"seed": args.seed, "max_iterations": args.max_iterations, "keep": args.keep}


def _results_done(out_dir: Path, args: argparse.Namespace) -> dict[tuple[int, str], Any]:
    """The results already in ``out_dir``, by (trial, configuration): none for a new campaign
    (a folder holding one is refused), those of the same campaign with ``--resume`` (one run
    with another seed, iteration limit or keep is refused: its results would not mix)."""
    manifest = out_dir / MANIFEST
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
    if not manifest.exists():
        raise ConfigError(f"--resume: {out_dir} holds no campaign (no {MANIFEST})")
    try:
        was = json.loads(manifest.read_text(encoding="utf-8"))
    except ValueError as exc:
        raise ConfigError(f"--resume: {manifest} is not a campaign's manifest ({exc})") from None
    differ = [f"--{k.replace('_', '-')} {was.get(k)}" for k, v in _manifest(args).items()
              if was.get(k) != v]  # fmt: skip
    if differ:
        raise ConfigError(
            f"--resume: the campaign in {out_dir} ran with {', '.join(differ)}: resume it with "
            "the same options, or start another with --out"
        )
    done = {}
    for path in sorted(out_dir.glob("trial-*.json")):
        try:
            row = json.loads(path.read_text(encoding="utf-8"))
            key = (int(row["trial"]), str(row["config"]))
        except (ValueError, KeyError, TypeError) as exc:  # not written by a campaign
            print(f"--resume: {path.name} is not a result ({exc}); that run is run again",
                  file=sys.stderr)  # fmt: skip
            continue
        if row.get("cause") != "stack":  # a stack that failed is no result: run it again
            done[key] = row
    return done


@contextlib.contextmanager
def _dask_client(scheduler: str | None, workers: int) -> Iterator[Any]:
    """A Dask client of the cluster at ``scheduler``, or of a cluster in this process with
    ``workers`` threads (each thread runs one trial's process at a time; its HTTP server on a
    free loopback port, so that campaigns side by side do not compete for Dask's 8787)."""
    from distributed import Client, LocalCluster

    if scheduler is None:
        with (
            LocalCluster(n_workers=1, threads_per_worker=workers, processes=False,
                         dashboard_address="127.0.0.1:0", memory_limit=0,
                         silence_logs=logging.ERROR) as cluster,
            Client(cluster) as client,
        ):  # fmt: skip
            yield client
        return
    host, _, port = scheduler.partition("://")[2].rpartition(":")
    if not host or not port.isdigit():
        raise ConfigError(f"--scheduler {scheduler}: expected tcp://HOST:PORT")
    try:
        socket.create_connection((host.strip("[]"), int(port)), timeout=10).close()  # at once
        client = Client(scheduler, timeout="15s")
    except (OSError, TimeoutError, ValueError) as exc:
        raise ConfigError(f"--scheduler {scheduler}: no Dask scheduler answered ({exc})") from None
    with client:
        yield client


def _failures(configs: dict[str, dict[str, Any]]) -> None:
    """The failed runs grouped by configuration and cause, with their recordings and the
    command that overlays them."""
    lines = []
    for n, c in configs.items():
        by_cause: dict[str, list[dict[str, Any]]] = {}
        for r in c["trials"]:
            if not r["converged"]:
                by_cause.setdefault(r["cause"], []).append(r)
        for cause, rows in sorted(by_cause.items()):
            trials = ", ".join(str(r["trial"]) for r in rows)
            lines.append(f"  {n} {cause} ({len(rows)}): trial(s) {trials}")
            recordings = [r["recording"] for r in rows if r.get("recording")]
            if recordings:
                more = f"  (and {len(recordings) - 12} more)" if len(recordings) > 12 else ""
                lines.append(f"    vservo report {' '.join(recordings[:12])}{more}")
    if lines:
        print("\nfailures (each run's recording and services' log kept beside its result):")
        print("\n".join(lines))


def cmd_campaign(args: argparse.Namespace) -> int:
    names = list(CONFIGURATIONS) if args.configs == "all" else args.configs.split(",")
    if args.workers < 1 or args.trials < 1:
        raise ConfigError("--workers and --trials must be at least 1")
    unknown = sorted(set(names) - set(CONFIGURATIONS))
    if unknown:
        raise ConfigError(
            f"unknown configuration(s) {unknown} (known: {', '.join(CONFIGURATIONS)}, all)"
        )
    out_dir = Path(args.out or Path("runs") / f"campaign-{args.seed}").resolve()
    done = _results_done(out_dir, args) if out_dir.exists() or args.resume else {}
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / MANIFEST, _manifest(args), say=False)
    tex = textures(out_dir)
    scenarios = {}
    for k in range(args.trials):
        for arm in sorted({n in ARM_CONFIGURATIONS for n in names}):
            scenarios[k, arm] = trial_scenario(args.seed, k, tex, args.max_iterations, arm)
            write_atomic(out_dir / _trial_file(k, arm), scenarios[k, arm].encode())
    shared = args.files == "shared"
    jobs = [
        {"trial": k, "config": name, "overrides": CONFIGURATIONS[name],
         "keep": args.keep, "scenario_file": _trial_file(k, name in ARM_CONFIGURATIONS),
         "scenario": scenarios[k, name in ARM_CONFIGURATIONS],
         "folder": str(out_dir) if shared else None}
        for name in names
        for k in range(args.trials)
        if (k, name) not in done
    ]  # fmt: skip
    where = args.scheduler or f"this machine, {args.workers} at a time"
    print(
        f"campaign: {args.trials} trials × {len(names)} configuration(s), seed {args.seed}, "
        f"on {where}; scenarios and recordings in {out_dir}"
        + (f"; {len(done)} run(s) done already, {len(jobs)} to run" if args.resume else ""),
        flush=True,
    )
    rows = [r for (k, name), r in done.items() if k < args.trials and name in names]
    resumed = len(rows)
    interrupted = False
    started = time.monotonic()
    with _dask_client(args.scheduler, args.workers) as client, Progress(len(jobs), "run") as bar:
        from distributed import Event, as_completed, wait

        stop = Event(f"vservo-campaign-stop-{uuid.uuid4().hex}", client=client)
        futures = [
            client.submit(campaign_task, job, stop.name, pure=False,
                          key=f"campaign-{args.seed}-{_stem(job['trial'], job['config'])}-"
                              f"{uuid.uuid4().hex[:8]}")
            for job in jobs
        ]  # fmt: skip
        by_future = dict(zip(futures, jobs, strict=True))
        taken: set[Any] = set()

        def take(fut: Any) -> None:
            taken.add(fut)
            failed = False
            try:
                row = fut.result()
            except Exception as exc:  # the task's own failure (its worker died too often,
                failed = True  # vservo not importable there), not the trial's: a row says it
                row = _stack_failure(by_future[fut], f"the Dask task failed: "
                                     f"{type(exc).__name__}: {exc}")  # fmt: skip
            if row is None:  # interrupted
                return
            for name, data in row.pop("files", {}).items():  # the client keeps them
                write_atomic(out_dir / name, data)
            if not shared or failed:
                write_json(out_dir / f"{_stem(row['trial'], row['config'])}.json", row,
                           say=False)  # fmt: skip
            rows.append(row)
            bar.advance()

        try:
            for fut in as_completed(futures):
                take(fut)
        except KeyboardInterrupt:
            interrupted = True
            stop.set()  # every running trial stops its stack; the runs not begun never will
            left = [f for f in futures if f not in taken]
            try:
                wait(left, timeout=INTERRUPT_WAIT_S)
            except TimeoutError:
                client.cancel(left)
            for fut in left:
                if fut.status in ("finished", "error"):
                    take(fut)
        with contextlib.suppress(Exception):  # a worker lost now: its servers went with it
            client.run(TrialServer.close_idle)
    wall_s = time.monotonic() - started
    if not interrupted:
        shutil.rmtree(out_dir / ".running", ignore_errors=True)
    for r in rows:  # file names relative to the folder, as results store them
        for field in ("recording", "log"):
            if r.get(field):
                r[field] = str(out_dir / Path(r[field]).name)
    configs = {n: summarise([r for r in rows if r["config"] == n]) for n in names}
    _print_table(configs)
    _failures(configs)
    for r in sorted(rows, key=lambda r: (r["config"], r["trial"])):
        if r["cause"] == "stack":  # the stack itself failed: say where to look
            print(f"\ntrial {r['trial']} {r['config']}: {r['error']}")
            if r.get("log"):
                print(f"  services' log: {r['log']}")
    ran = len(rows) - resumed
    per_hour = ran / wall_s * 3600 if ran and wall_s > 0 else None
    print(f"\n{ran} run(s) in {wall_s:.0f} s: {fmt(per_hour, '.0f')} runs per hour on {where}")
    result = {
        "benchmark": "campaign",
        "machine": machine_info(),
        "scheduler": args.scheduler,
        "workers": None if args.scheduler else args.workers,
        "trials": args.trials,
        "seed": args.seed,
        "runs_done": len(rows),
        "runs_planned": len(jobs) + resumed,
        "runs_resumed": resumed,
        "wall_s": wall_s,
        "runs_per_hour": per_hour,
        "interrupted": interrupted,
        "success_rate": configs[names[0]]["success_rate"],
        "configurations": configs,
    }
    write_json(args.json, result)
    if interrupted:
        print(
            f"vservo bench campaign: interrupted after {len(rows)} of {len(jobs) + resumed} "
            "runs; every trial's stack is stopped"
            + (f", the runs done are in {args.json}" if args.json else "")
            + f"; continue with --resume --out {out_dir}",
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
        help="trials at once on this machine (default: the number of cores; without --scheduler)",
    )
    p.add_argument(
        "--scheduler",
        default=None,
        metavar="tcp://HOST:PORT",
        help="run the trials on this Dask cluster (default: on this machine)",
    )
    p.add_argument(
        "--files",
        choices=("shared", "client"),
        default="shared",
        help="shared: every worker writes recordings and results into --out, a path they all "
        "see (default); client: they come back to this machine with each result",
    )
    p.add_argument("--resume", action="store_true",
                   help="continue the campaign in --out, skipping the runs done")  # fmt: skip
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


if __name__ == "__main__":  # --serve: trials as JSON lines in, their rows as JSON lines out
    with exit_quietly_on_interrupt():
        if sys.argv[1:] != ["--serve"]:
            raise SystemExit("usage: python -m deploy.bench.campaign --serve")
        die_with_parent()  # its worker gone (killed, its host lost): stop the stack
        serve_trials()
