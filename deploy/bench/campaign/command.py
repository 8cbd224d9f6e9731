"""``vservo bench campaign``: plan the runs (trials × configurations, minus those a resumed
campaign has), run them as Dask tasks, and report."""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import logging
import os
import shutil
import socket
import sys
import time
import uuid
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from vservo.deploy.bench.campaign.results import (
    MANIFEST,
    CampaignResult,
    TrialRow,
    manifest,
    print_failures,
    print_table,
    results_done,
    runs_per_hour,
    summarise,
)
from vservo.deploy.bench.campaign.sampling import (
    assets,
    by_configuration,
    pose_type,
    stem,
    textures,
    trial_file,
    trial_scenario,
)
from vservo.deploy.bench.campaign.server import TrialServer
from vservo.deploy.bench.campaign.spec import Campaign, builtin, builtin_names, load_campaign
from vservo.deploy.bench.campaign.task import campaign_task, stack_failure
from vservo.deploy.bench.common import fmt, machine_info
from vservo.deploy.interrupt import Progress, exit_interrupted
from vservo.deploy.output import write_atomic, write_json
from vservo.shared.config import ConfigError

INTERRUPT_WAIT_S = 30.0  # how long an interrupted campaign waits for its runs to stop


@dataclass
class _Plan:
    """The campaign's configurations, its folder, the runs it has (``done``) and the runs to
    do (``jobs``: one description per Dask task)."""

    names: list[str]
    campaigns: dict[str, Campaign]  # configuration → its campaign
    out_dir: Path
    done: dict[tuple[int, str], TrialRow]
    jobs: list[dict[str, Any]]


def configurations(args: argparse.Namespace) -> dict[str, Campaign]:
    """The configurations a campaign can compare, each with its campaign: those of
    ``--scenario``'s file, else the built-in ones."""
    if args.scenario:
        return by_configuration([load_campaign(args.scenario)])
    return by_configuration(builtin())


def _plan(args: argparse.Namespace) -> _Plan:
    """Check the options, write the manifest, the textures and every trial's scenario into the
    campaign's folder, and list the runs to do."""
    known = configurations(args)
    configs = args.configs or ("all" if args.scenario else "default")
    names = list(known) if configs == "all" else configs.split(",")
    if args.workers < 1 or args.trials < 1:
        raise ConfigError("--workers and --trials must be at least 1")
    unknown = sorted(set(names) - set(known))
    if unknown:
        raise ConfigError(f"unknown configuration(s) {unknown} (known: {', '.join(known)}, all)")
    out_dir = Path(args.out or Path("runs") / f"campaign-{args.seed}").resolve()
    arm = {n: c.arm for n, c in known.items()}
    done = results_done(out_dir, args, arm) if out_dir.exists() or args.resume else {}
    out_dir.mkdir(parents=True, exist_ok=True)
    write_json(out_dir / MANIFEST, manifest(args), say=False)
    used = {known[n].key: known[n] for n in names}.values()
    scenarios: dict[tuple[int, str], str] = {}
    for campaign in used:
        tex = textures(campaign, out_dir)
        for k in range(args.trials):
            text = trial_scenario(
                campaign, args.seed, k, tex, args.max_iterations, args.keep == "all"
            )
            scenarios[k, campaign.key] = text
            write_atomic(out_dir / trial_file(k, campaign), text.encode())
    jobs = [
        {
            "trial": k,
            "config": name,
            "overrides": known[name].configurations[name],
            "keep": args.keep,
            "scenario_file": trial_file(k, known[name]),
            "scenario": scenarios[k, known[name].key],
            "folder": str(out_dir) if args.files == "shared" else None,
            "assets": {} if args.files == "shared" else assets(known[name]),
            "arm": known[name].arm,
        }
        for name in names
        for k in range(args.trials)
        if (k, name) not in done
    ]
    return _Plan(names, known, out_dir, done, jobs)


@contextlib.contextmanager
def _dask_client(scheduler: str | None, workers: int) -> Iterator[Any]:
    """A Dask client of the cluster at ``scheduler``, or of a cluster in this process with
    ``workers`` threads (each thread runs one trial's process at a time; its HTTP server on a
    free loopback port, so that campaigns side by side do not compete for Dask's 8787)."""
    from distributed import Client, LocalCluster

    if scheduler is None:
        with (
            LocalCluster(
                n_workers=1,
                threads_per_worker=workers,
                processes=False,
                dashboard_address="127.0.0.1:0",
                memory_limit=0,
                silence_logs=logging.ERROR,
            ) as cluster,
            Client(cluster) as client,
        ):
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


def _run_jobs(args: argparse.Namespace, plan: _Plan) -> tuple[list[TrialRow], bool]:
    """Every job as a Dask task, with progress; each row stored beside its recording as it
    comes. Ctrl-C stops every running trial's stack (the runs not begun never will). Returns
    the rows of the runs done and whether the campaign was interrupted."""
    from distributed import Event, as_completed, wait

    rows: list[TrialRow] = []
    interrupted = False
    with (
        _dask_client(args.scheduler, args.workers) as client,
        Progress(len(plan.jobs), "run") as bar,
    ):
        stop = Event(f"vservo-campaign-stop-{uuid.uuid4().hex}", client=client)
        futures = [
            client.submit(
                campaign_task,
                job,
                stop.name,
                pure=False,
                key=f"campaign-{args.seed}-{stem(job['trial'], job['config'])}-"
                f"{uuid.uuid4().hex[:8]}",
            )
            for job in plan.jobs
        ]
        by_future = dict(zip(futures, plan.jobs, strict=True))
        taken: set[Any] = set()

        def take(fut: Any) -> None:
            taken.add(fut)
            stored = args.files == "shared"  # the task wrote its row itself
            try:
                done = fut.result()
            except Exception as exc:  # the task's own failure (its worker died too often,
                # vservo not importable there), not the trial's: a row says it
                row = stack_failure(
                    by_future[fut], f"the Dask task failed: {type(exc).__name__}: {exc}"
                )
                files: dict[str, bytes] = {}
                stored = False
            else:
                if done is None:  # interrupted
                    return
                row, files = done
            for name, data in files.items():  # the client keeps them
                write_atomic(plan.out_dir / name, data)
            if not stored:
                write_json(plan.out_dir / f"{stem(row.trial, row.config)}.json", row, say=False)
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
    return rows, interrupted


def _located(row: TrialRow, out_dir: Path) -> TrialRow:
    """``row`` with its kept files' paths in ``out_dir`` (rows store them relative)."""
    return dataclasses.replace(
        row,
        recording=str(out_dir / Path(row.recording).name) if row.recording else None,
        log=str(out_dir / Path(row.log).name) if row.log else None,
    )


def cmd_campaign(args: argparse.Namespace) -> int:
    plan = _plan(args)
    where = args.scheduler or f"this machine, {args.workers} at a time"
    print(
        f"campaign: {args.trials} trials × {len(plan.names)} configuration(s), seed {args.seed},"
        f" on {where}; scenarios and recordings in {plan.out_dir}"
        + (
            f"; {len(plan.done)} run(s) done already, {len(plan.jobs)} to run"
            if args.resume
            else ""
        ),
        flush=True,
    )
    resumed = [r for (k, n), r in plan.done.items() if k < args.trials and n in plan.names]
    started = time.monotonic()
    ran, interrupted = _run_jobs(args, plan)
    wall_s = time.monotonic() - started
    if not interrupted:
        shutil.rmtree(plan.out_dir / ".running", ignore_errors=True)
    rows = [_located(r, plan.out_dir) for r in resumed + ran]
    configs = {
        n: summarise([r for r in rows if r.config == n], pose_type(plan.campaigns[n]))
        for n in plan.names
    }
    print_table(configs)
    print_failures(configs)
    per_hour = runs_per_hour(len(ran), wall_s)
    print(f"\n{len(ran)} run(s) in {wall_s:.0f} s: {fmt(per_hour, '.0f')} runs per hour on {where}")
    result = CampaignResult(
        machine=machine_info(),
        scheduler=args.scheduler,
        workers=None if args.scheduler else args.workers,
        trials=args.trials,
        seed=args.seed,
        runs_done=len(rows),
        runs_planned=len(plan.jobs) + len(resumed),
        runs_resumed=len(resumed),
        wall_s=wall_s,
        runs_per_hour=per_hour,
        interrupted=interrupted,
        success_rate=configs[plan.names[0]].success_rate,
        configurations=configs,
    )
    write_json(args.json, result)
    if interrupted:
        print(
            f"vservo bench campaign: interrupted after {len(rows)} of "
            f"{len(plan.jobs) + len(resumed)} runs; every trial's stack is stopped"
            + (f", the runs done are in {args.json}" if args.json else "")
            + f"; continue with --resume --out {plan.out_dir}",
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
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the campaign in --out, skipping the runs done",
    )
    p.add_argument(
        "--scenario",
        default=None,
        metavar="CAMPAIGN.toml",
        help="a campaign of your own scenario: a scenario file with a [campaign] section "
        "(docs/campaigns.md); default: the built-in campaigns",
    )
    p.add_argument(
        "--configs",
        default=None,
        help="comma list of configurations, or all (default: default; with --scenario: all "
        f"of its file). Built in: {', '.join(builtin_names())}",
    )
    p.add_argument("--max-iterations", type=int, default=300)
    p.add_argument(
        "--keep",
        choices=("failures", "all"),
        default="failures",
        help="which recordings to keep (failures: JPEG frames; all: PNG frames, baselines "
        "that vservo replay --check reproduces)",
    )
    p.add_argument("--out", default=None, help="folder for trial scenarios and recordings")
    p.add_argument("--json", default=None)
    p.set_defaults(func=cmd_campaign)
