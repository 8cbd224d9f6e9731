"""The trial server (``python -m vservo.deploy.bench.campaign.server``): a process that keeps one
stack and runs trials on it one after another, as episodes of one supervisor
(``deploy.supervisor``), without starting its processes again; and ``TrialServer``, the handle a
worker thread keeps of its server."""

from __future__ import annotations

import contextlib
import io
import json
import os
import select
import signal
import subprocess
import sys
import tempfile
import threading
from typing import Any

from vservo.deploy.bench.campaign.results import TrialRow
from vservo.deploy.interrupt import exit_quietly_on_interrupt
from vservo.deploy.processes import free_endpoint, terminate
from vservo.deploy.results import RunRow, to_json
from vservo.shared.config import ConfigError
from vservo.shared.runtime import die_with_parent

IDLE_S = 120.0  # a trial server given no trial for this long stops its stack and ends
POLL_S = 1.0  # how often a running trial looks whether the campaign was interrupted
CLOSE_TIMEOUT_S = 30.0  # how long a server whose input ended may take to stop its stack


def serve_trials() -> None:
    """One trial's description as a JSON line in, its row as a JSON line out, each run an
    episode of the same stack (its own robot name and Zenoh port on this host). A run whose
    stack failed stopped it; the next run starts a fresh one. Ends, stopping its stack, at the
    end of its input or after ``IDLE_S`` without a trial."""
    from vservo.deploy.supervisor import Supervisor

    supervisor: Supervisor | None = None
    try:
        while select.select([sys.stdin], [], [], IDLE_S)[0]:
            line = sys.stdin.readline()
            if not line:
                break
            trial = json.loads(line)
            if supervisor is None or supervisor.failure or supervisor.shutting_down:
                supervisor = Supervisor(
                    trial["scenario"],
                    robot=f"camp{os.getpid()}",
                    endpoint=free_endpoint(),
                    overrides=trial["overrides"],
                    log=lambda _line: None,
                )
            print(json.dumps(to_json(run_trial(trial, supervisor))), flush=True)
    finally:
        if supervisor is not None:
            supervisor.shutdown()


def run_trial(trial: dict[str, Any], supervisor: Any) -> TrialRow:
    """One trial of one configuration, as the next episode of ``supervisor``'s stack: its
    recording and its services' log go where ``trial`` says."""
    from vservo.deploy.runner import RunFailed, RunOptions, run
    from vservo.deploy.supervisor import SupervisorError

    name = {"trial": trial["trial"], "config": trial["config"]}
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
        return TrialRow(**name, **RunRow.stack_failure(str(exc)))
    return TrialRow(**name, **RunRow.outcome(r.summary, r.mismatches), episode=supervisor.episode)


class TrialServer:
    """A trial server process of one worker thread: started by that thread, it dies with it
    (parent-death signal), so a killed worker leaves no stack behind."""

    _local = threading.local()
    _all: set[TrialServer] = set()
    _lock = threading.Lock()

    def __init__(self) -> None:
        from vservo.deploy.supervisor import SERVICE_ENV  # the server hosts its stack's network

        self._stderr = tempfile.TemporaryFile("w+", encoding="utf-8")  # never a full pipe
        self.proc = subprocess.Popen(
            [sys.executable, "-m", __name__],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=self._stderr,
            text=True,
            env={**SERVICE_ENV, **os.environ},
        )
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

        def end_input(proc: subprocess.Popen[Any]) -> None:
            if proc.stdin is not None and not proc.stdin.closed:
                with contextlib.suppress(OSError):
                    proc.stdin.close()

        terminate([self.proc], CLOSE_TIMEOUT_S, ask=end_input)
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


if __name__ == "__main__":  # trials as JSON lines in, their rows as JSON lines out
    with exit_quietly_on_interrupt():
        die_with_parent()  # its worker gone (killed, its host lost): stop the stack
        serve_trials()
