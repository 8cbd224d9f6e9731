"""One run of a campaign as a Dask task (``campaign_task``), on whichever worker the scheduler
chose: the trial runs on that worker thread's trial server, in a private folder, with a Zenoh
network of its own on this host."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import tempfile
from pathlib import Path
from typing import Any

from vservo.deploy.bench.campaign.results import TrialRow
from vservo.deploy.bench.campaign.sampling import photos, stem
from vservo.deploy.bench.campaign.server import TrialServer
from vservo.deploy.interrupt import EXIT_INTERRUPTED
from vservo.deploy.output import write_json
from vservo.deploy.results import RunRow


def campaign_task(job: dict[str, Any], stop: str) -> tuple[TrialRow, dict[str, bytes]] | None:
    """One run (``job``: its trial, configuration, scenario and where its files go).

    With ``job["folder"]`` (a folder every worker can write, at the same path), the files the
    run keeps (``job["keep"]``: its recording and log, all or those of failures) are moved
    there and its row written there atomically, as ``trial-K-CONFIG.json``, before the task
    returns: a client that dies loses nothing a worker finished. Without it, the task returns
    those files' bytes by name, for the client to write.
    Returns the row (file names relative to the campaign's folder) and those bytes; None if
    the campaign was interrupted (the Dask event named ``stop``) before the run ended."""
    from distributed import Event

    interrupted = Event(stop)
    if interrupted.is_set():  # the campaign was interrupted before this run began
        return None
    name = stem(job["trial"], job["config"])
    folder = Path(job["folder"]) if job["folder"] else None
    work = Path(tempfile.mkdtemp(prefix=f"{name}.", dir=running(folder) if folder else None))
    try:
        if folder is None:  # the scenario and its textures, on this host
            photos(work)
            for asset, data in job["assets"].items():
                (work / asset).write_bytes(data)
            (work / job["scenario_file"]).write_text(job["scenario"], encoding="utf-8")
        trial = {
            "trial": job["trial"],
            "config": job["config"],
            "scenario": str((folder or work) / job["scenario_file"]),
            "record": str(work / f"{name}.rrd"),
            "log": str(work / f"{name}.log"),
            "overrides": job["overrides"],
        }
        server = TrialServer.of_this_thread()
        line, said = server.run(trial, interrupted)
        if line is None and server.proc.returncode == EXIT_INTERRUPTED:
            return None  # stopped before its end: nothing to keep
        row = _row(job, server.proc.returncode, line, said)
        keep = not row.converged or job["keep"] == "all"
        kept = [n for n in (f"{name}.rrd", f"{name}.log") if keep and (work / n).exists()]
        row = dataclasses.replace(
            row,
            recording=f"{name}.rrd" if f"{name}.rrd" in kept else None,
            log=f"{name}.log" if f"{name}.log" in kept else None,
        )
        if folder is None:
            return row, {n: (work / n).read_bytes() for n in kept}
        for n in kept:
            os.replace(work / n, folder / n)
        write_json(folder / f"{name}.json", row, say=False)
        return row, {}
    finally:
        shutil.rmtree(work, ignore_errors=True)


def running(folder: Path) -> Path:
    """Where the runs in progress of a campaign in ``folder`` keep their files."""
    path = folder / ".running"
    path.mkdir(parents=True, exist_ok=True)
    return path


def stack_failure(job: dict[str, Any], error: str) -> TrialRow:
    """The row of ``job``'s run, whose stack did not run to its end."""
    return TrialRow(trial=job["trial"], config=job["config"], **RunRow.stack_failure(error))


def _row(job: dict[str, Any], code: int | None, line: str | None, stderr: str) -> TrialRow:
    """The row a trial server printed, or (it printed none) a stack failure saying how the
    server ended."""
    try:
        return TrialRow.read(json.loads(line or ""), job["arm"])
    except json.JSONDecodeError:
        said = (stderr.strip().splitlines() or ["(no output)"])[-1]
        return stack_failure(job, f"the trial server ended with code {code}: {said}")
