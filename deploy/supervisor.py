"""The process supervisor: starts the stack's services, waits for each stage's liveliness
tokens, forwards their logs with a ``[name]`` prefix, restarts a crashed or hung service with
backoff, answers status queries over Zenoh, and stops everything cleanly.

``vservo up`` (``deploy.up``) runs it in the foreground; ``vservo run`` uses the same class
in-process; ``deploy.status`` asks a running one for its table. The supervisor's session
listens on the stack's endpoint; services connect to it. Children get SIGTERM if the
supervisor dies (Linux parent-death signal) and run in their own session, so a terminal's
Ctrl-C reaches only the supervisor, which then stops them in order. While it runs an episode
in a mode the stack file lists (real time by default), it holds the stack's CPU wake-up
latency request (``deploy.cpu_latency``), which the kernel drops when the supervisor ends,
however it ends.

A started stack can serve one run after another (``begin_episode``, then ``start`` again):
instead of new processes, each stage is announced an ``Episode`` with its services' command
lines for the next run, and every service runs its loop again from the start on that
episode's keys (``shared.runtime``); ``hold`` ends the loops of some services, or of all,
without stopping them. Starting ten processes, importing their libraries and loading their
compiled kernels is most of a short run's time.
"""

from __future__ import annotations

import argparse
import os
import shlex
import subprocess
import sys
import threading
import time
import uuid
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import msgpack

from vservo.deploy import THREADS
from vservo.deploy.catalogue import PROFILES, load_scenario, load_stack, scenario_file
from vservo.deploy.children import SETTLED, Act, Child, ChildState, decide
from vservo.deploy.cpu_latency import CpuLatencyRequest
from vservo.deploy.processes import STOP_TIMEOUT_S, cpu_seconds, exit_text, terminate
from vservo.shared.bus import DEFAULT_ENDPOINT, Bus, BusConfig, BusError
from vservo.shared.config import ConfigError, StackConfig
from vservo.shared.config.stack import NO_CPU_LATENCY_REQUEST
from vservo.shared.messages import Episode, Status
from vservo.shared.runtime import parse_overrides

RECORDER_CATCH_UP_S = 15.0  # how long a run's end waits for the recorder to log its last frame
# The environment of every service (an environment that sets these itself wins): one thread
# for BLAS and OpenCV (``deploy.THREADS``), and large freed blocks kept — glibc's allocator
# hands a large freed block back to the kernel at once (above its mmap threshold, or by
# trimming the heap), and the next frame's block of the same size faults its pages in again:
# a camera frame's 7 MB temporaries cost more in page faults than in arithmetic.
SERVICE_ENV = {
    **THREADS,
    "MALLOC_MMAP_THRESHOLD_": str(64 << 20),
    "MALLOC_TRIM_THRESHOLD_": str(256 << 20),
}


class SupervisorError(RuntimeError):
    """The stack could not be started or a service keeps failing."""


def profile_files(profile: str | None) -> tuple[str | None, str | None]:
    """``(hub.json5, service.json5)`` of a profile folder, or of a packaged profile given by
    name (``multihost``, ``secure``: ``deploy/zenoh/<name>``), ``(None, None)`` without one;
    ``ConfigError`` if either is missing."""
    if profile is None:
        return None, None
    folder = Path(profile)
    if not folder.is_dir() and (PROFILES / profile).is_dir():
        folder = PROFILES / profile
    files = (folder / "hub.json5", folder / "service.json5")
    for f in files:
        if not f.is_file():
            raise ConfigError(f"{folder}: not a Zenoh profile (no {f.name}; see deploy/zenoh/)")
    return str(files[0]), str(files[1])


class EpisodeAnnouncer:
    """The supervisor's side of episodes: what it last announced to each service (its
    command line for the current episode, or "" to idle), published on the stack's episode
    key and answered to a service that asks (one started or restarted during an episode)."""

    def __init__(self, bus: Bus) -> None:
        self._bus = bus
        self._lock = threading.Lock()
        self.seq = 0
        self.args: dict[str, str] = {}

    def open(self) -> None:
        self._pub = self._bus.publisher(self._bus.keys.episodes)
        self._bus.queryable(self._bus.keys.episodes, self._answer)

    def announce(self, seq: int, args: dict[str, str]) -> None:
        """Episode ``seq`` to the services of ``args``: run it with that command line, or
        ("") end their loops."""
        with self._lock:
            self.seq = seq
            self.args.update(args)
        self._pub.put(Episode(seq=seq, stamp=time.time(), args=args))

    def _answer(self) -> bytes:
        with self._lock:
            return Episode(seq=self.seq, stamp=time.time(), args=dict(self.args)).encode()


class Supervisor:
    """Supervise the stack of one robot namespace.

    ``scenario``: name or path; ``overrides``: ``section.field=value`` strings passed to every
    service; ``service_args``: extra arguments per service (e.g. the recorder's output).
    ``log``: where prefixed log lines go. The supervisor's session hosts the network on
    ``endpoint``, or with ``join`` connects to a network hosted elsewhere (another host's
    supervisor); its services connect to the same place. ``profile``: a folder with
    ``hub.json5`` and ``service.json5`` (see ``deploy/zenoh/``).
    """

    def __init__(
        self,
        scenario: str,
        *,
        robot: str = "robot0",
        endpoint: str = DEFAULT_ENDPOINT,
        join: str | None = None,
        stack: StackConfig | None = None,
        overrides: Sequence[str] = (),
        service_args: dict[str, list[str]] | None = None,
        profile: str | None = None,
        log: Callable[[str], None] = print,
    ) -> None:
        self.scenario = scenario
        sc = load_scenario(scenario).with_overrides(**parse_overrides(overrides))  # fail fast
        self.config = sc  # the scenario as the services run it
        self.robot = robot
        self.endpoint = join or endpoint
        self._stack_config = stack or load_stack()
        self.stack = self._stack_config.for_scenario(sc)
        if "features" in self.stack.order:  # it reads the goal image: fail before starting
            sc.check_reference()
        self.log = log
        hub_file, service_file = profile_files(profile)
        if join:
            conf = BusConfig(
                robot=robot, connect=(join,), config_file=service_file, name="supervisor"
            )
        else:
            conf = BusConfig(
                robot=robot, listen=(endpoint,), connect=(), config_file=hub_file, name="supervisor"
            )
        self.bus = Bus(conf)
        self._service_file = service_file
        self.children = {name: Child(name, []) for name in self.stack.order}
        self._set_argv(scenario, overrides, service_args or {})
        self.episode = 0  # the run the stack serves (begin_episode)
        self._episodes = EpisodeAnnouncer(self.bus)
        self._episodes.args = {name: self._line(c) for name, c in self.children.items()}
        self._spawned = False
        self._alive_watch: Any = None
        self.failure: str | None = None
        self._alive: set[str] = set()
        self._cond = threading.Condition()
        self._shutdown = threading.Event()
        self._monitor: threading.Thread | None = None
        self.cpu_latency = CpuLatencyRequest(self.stack.cpu_latency_us)
        self._said_cpu_latency = False

    # ------------------------------------------------------------------ lifecycle
    def open(self) -> None:
        """Join the bus as its listening hub, with the status queryable and the monitor; the
        caller may subscribe on ``self.bus`` before ``start`` so that it misses no frame."""
        if self._monitor is not None:
            return
        try:
            self.bus.open()
        except BusError as exc:
            raise SupervisorError(f"on {self.endpoint}: {exc}") from None
        self.bus.declare_alive("supervisor")
        self._alive_watch = self.bus.watch_alive(self._on_alive_in(0))
        self._episodes.open()
        status_inbox = self.bus.subscribe({self.bus.keys.status_all: Status}, depth=256)
        threading.Thread(
            target=self._collect_status, args=(status_inbox,), daemon=True, name="status"
        ).start()
        self.bus.queryable(self.bus.keys.supervisor, self._answer_status)
        self._monitor = threading.Thread(target=self._monitor_loop, name="monitor", daemon=True)
        self._monitor.start()

    def _request_cpu_latency(self) -> None:
        """Hold the stack's CPU wake-up latency request for an episode whose run mode asks
        for it (``StackConfig.cpu_latency_modes``), release it for one that does not; say
        once why where it cannot be held."""
        mode = self.config.run.mode
        if self.stack.cpu_latency_us == NO_CPU_LATENCY_REQUEST:
            self.cpu_latency.release(
                f"not requested (stack files: cpu_latency_us = {NO_CPU_LATENCY_REQUEST})"
            )
            return
        if not self.stack.wants_cpu_latency(mode):
            self.cpu_latency.release(f"not requested in {mode} (stack files: cpu_latency_modes)")
            return
        if not self.cpu_latency.held and not self.cpu_latency.hold():
            if not self._said_cpu_latency:
                self._said_cpu_latency = True
                self.log(
                    f"[supervisor] CPU wake-up latency {self.cpu_latency.status}: frames after "
                    "an idle gap wait for the CPUs to wake (stack files: cpu_latency_us)"
                )

    def _set_argv(
        self, scenario: str, overrides: Sequence[str], service_args: dict[str, list[str]]
    ) -> None:
        """Every child's command line for a run of ``scenario``."""
        common = [
            "--scenario",
            str(scenario_file(scenario)),
            "--robot",
            self.robot,
            "--connect",
            self.endpoint,
        ]
        for item in overrides:
            common += ["--set", item]
        if self._service_file:
            common += ["--zenoh-config", self._service_file]
        for name, child in self.children.items():
            child.argv = [
                sys.executable,
                "-m",
                f"vservo.services.{name}",
                *common,
                *service_args.get(name, []),
            ]

    @staticmethod
    def _line(child: Child) -> str:
        """A child's arguments (after ``-m services.<name>``), as an ``Episode`` gives them."""
        return shlex.join(child.argv[3:])

    def begin_episode(
        self,
        scenario: str,
        overrides: Sequence[str] = (),
        service_args: dict[str, list[str]] | None = None,
    ) -> None:
        """Prepare the next run of a started stack: its command lines and keys (subscribe on
        ``bus.keys`` now to miss no frame of it); ``start`` then announces it stage by stage.
        ``SupervisorError`` if the stack failed, or the scenario needs other services."""
        sc = load_scenario(scenario).with_overrides(**parse_overrides(overrides))
        if "features" in self.stack.order:
            sc.check_reference()
        if self.failure:
            raise SupervisorError(f"the stack failed: {self.failure}")
        if self._stack_config.for_scenario(sc).order != self.stack.order:
            raise SupervisorError(f"{scenario} needs other services than this stack's")
        with self._cond:
            self.episode += 1
            self.scenario = scenario
            self.config = sc
            self._set_argv(scenario, overrides, service_args or {})
            for child in self.children.values():
                child.argv += ["--episode", str(self.episode)]  # for a restart during it
                child.status = {}
                if child.state == ChildState.READY:
                    child.state = ChildState.STARTING
            self._alive.clear()
            self.bus.keys = self.bus.keys.of_episode(self.episode)
        old = self._alive_watch
        self._alive_watch = self.bus.watch_alive(self._on_alive_in(self.episode))
        if old is not None:
            self.bus.undeclare(old)

    def _announce(self, names: Sequence[str], *, idle: bool = False) -> None:
        """Announce the current episode to ``names``: run it, or (``idle``) end their loops."""
        with self._cond:
            args = {n: "" if idle else self._line(self.children[n]) for n in names}
        self._episodes.announce(self.episode, args)

    def wait_for_recorder(self, seq: int, timeout: float = RECORDER_CATCH_UP_S) -> None:
        """Give the recorder time (at most ``timeout``) to log frame ``seq`` whole before it is
        stopped: until its status reports that frame's command and servo error recorded, or it
        is not running."""

        def caught_up() -> bool:
            row = next((r for r in self.table() if r["name"] == "recorder"), None)
            if row is None or row["state"] in SETTLED:
                return True
            return row["seq"] is not None and row["seq"] >= seq

        self.wait(caught_up, timeout=timeout)

    def idle(self, names: Sequence[str] | None = None, timeout: float = STOP_TIMEOUT_S) -> None:
        """End the loops of ``names`` (default: every service) without stopping their
        processes, and wait until each says it idles (the recorder: its file closed) or is
        not running; ``SupervisorError`` if one does not within ``timeout``. Idling the
        whole stack ends its CPU wake-up latency request until the next episode starts."""
        names = list(names or self.stack.order)
        self._announce(names, idle=True)
        if set(names) == set(self.stack.order):
            self.cpu_latency.release()

        def idling() -> bool:
            return all(
                (c.proc is None or c.proc.poll() is not None)
                or (c.status.get("service_state") == "idle")
                for c in (self.children[n] for n in names)
            )

        if not self.wait(idling, timeout) or not idling():
            raise SupervisorError(
                f"{', '.join(n for n in names)} did not end episode {self.episode} in time"
                + (f": {self.failure}" if self.failure else "")
            )

    def start(self) -> None:
        """``open`` if needed, then start every stage (the first time: its processes; after
        ``begin_episode``: the episode announced to them), waiting for its tokens; raise
        ``SupervisorError`` (after stopping what started) if a stage does not come up."""
        self.open()
        self._request_cpu_latency()
        try:
            for stage in self.stack.stages:
                if self._spawned:
                    self._announce(stage)
                else:
                    with self._cond:
                        for name in stage:
                            self._spawn(self.children[name])
                timeout = max(self.stack.policy(n).ready_timeout_s for n in stage)
                self._wait_ready(stage, timeout)
            self._spawned = True
        except SupervisorError:
            self.shutdown()
            raise

    def _wait_ready(self, stage: Sequence[str], timeout: float) -> None:
        deadline = time.monotonic() + timeout
        with self._cond:
            while True:
                missing = [n for n in stage if n not in self._alive]
                if not missing:
                    return
                if self.failure:
                    raise SupervisorError(self.failure)
                if self._shutdown.is_set():
                    raise SupervisorError("shut down while the stack was starting")
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    raise SupervisorError(
                        f"{', '.join(missing)} not ready within {timeout:g} s "
                        "(no liveliness token):\n"
                        + "\n".join(self._describe(self.children[n]) for n in missing)
                    )
                self._cond.wait(remaining)  # woken by every token, status and reaped exit

    def _describe(self, child: Child) -> str:
        """One line on what a child is doing: pid, whether it runs, CPU time used (from
        /proc: a busy process computes, an idle one waits), and the last line it logged."""
        proc = child.proc
        if proc is None:
            return f"  {child.name}: not started"
        code = proc.poll()
        if code is not None:
            where = f"exited ({exit_text(code)})"
        else:
            where = f"running, {cpu_seconds(proc.pid):.1f} s of CPU"
        said = child.last_line or "(nothing logged)"
        return f"  {child.name} (pid {proc.pid}, {child.state}, {where}): last said {said!r}"

    @property
    def shutting_down(self) -> bool:
        """Asked to shut down (``shutdown``, ``request_shutdown``): it serves no further run."""
        return self._shutdown.is_set()

    def request_shutdown(self) -> None:
        """Ask ``wait`` and a starting stack to give up (from a signal watcher); ``shutdown``
        then stops the children."""
        self._shutdown.set()
        with self._cond:
            self._cond.notify_all()

    def shutdown(self) -> None:
        """Stop every child (last stage first: SIGTERM, SIGKILL what has not exited after
        ``STOP_TIMEOUT_S``) and close the bus. Safe to call twice."""
        self.request_shutdown()
        if self._monitor is not None and self._monitor is not threading.current_thread():
            self._monitor.join(timeout=5.0)
        with self._cond:
            children = [self.children[n] for n in reversed(self.stack.order)]
        running = [c for c in children if c.proc is not None]

        def killing(i: int) -> None:
            self.log(f"[supervisor] {running[i].name} did not stop in time; killing it")

        terminate([c.proc for c in running if c.proc], on_kill=killing)
        for child in running:
            assert child.proc is not None
            child.exit_code = child.proc.returncode
            if child.state != ChildState.FAILED:
                child.state = ChildState.STOPPED
        self.cpu_latency.release()
        self.bus.close()

    def retire(self, name: str) -> None:
        """Stop one service for good (SIGTERM, then SIGKILL after ``STOP_TIMEOUT_S``), never
        to be restarted: the runner holds the simulator still once the run is over."""
        with self._cond:
            child = self.children[name]
            child.state = ChildState.STOPPED  # the monitor leaves stopped children alone
            child.restart_at = None
        if child.proc is None:
            return
        terminate([child.proc])
        child.exit_code = child.proc.returncode

    def wait(
        self, stop_when: Callable[[], bool] = lambda: False, timeout: float | None = None
    ) -> bool:
        """Block until a signal, a service failing for good, ``stop_when()`` (asked whenever
        the table changes: a status, a token, a reaped exit) or ``timeout`` seconds; return
        whether it ended before the timeout."""
        with self._cond:
            return self._cond.wait_for(
                lambda: self._shutdown.is_set() or bool(self.failure) or stop_when(), timeout
            )

    # ------------------------------------------------------------------ internals
    def _spawn(self, child: Child) -> None:
        env = {**SERVICE_ENV, **os.environ, "PYTHONUNBUFFERED": "1"}
        child.proc = subprocess.Popen(
            child.argv,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
            text=True,
            bufsize=1,
            env=env,
            start_new_session=True,
            # No preexec_fn: Python code between fork and exec in this multi-threaded process
            # can hang the child on a lock another thread held at the fork. Each service asks
            # for its parent-death signal itself (shared.runtime.die_with_parent); the
            # niceness is set from here.
        )
        nice = self.stack.policy(child.name).nice
        if nice:
            try:
                os.setpriority(os.PRIO_PROCESS, child.proc.pid, nice)
            except OSError as exc:
                self.log(f"[supervisor] cannot renice {child.name}: {exc}")
        child.state = ChildState.STARTING
        child.restart_at = None
        child.last_beat, child.loop_age_s, child.hung = None, 0.0, None
        child.forwarder = threading.Thread(
            target=self._forward,
            args=(child.name, child.proc),
            daemon=True,
            name=f"log-{child.name}",
        )
        child.forwarder.start()

    def _forward(self, name: str, proc: subprocess.Popen[str]) -> None:
        assert proc.stdout is not None
        for line in proc.stdout:
            line = line.rstrip()
            self.children[name].last_line = line
            if line.startswith("ERROR "):  # shared.runtime's format: LEVEL logger: message
                self.children[name].error_line = line
            self.log(f"[{name}] {line}")

    def _on_alive_in(self, episode: int) -> Callable[[str, bool], None]:
        """The liveliness watch of ``episode``'s tokens (a late change of an older one's
        tokens counts for nothing)."""
        return lambda name, alive: self._on_alive(name, alive, episode)

    def _on_alive(self, name: str, alive: bool, episode: int) -> None:
        with self._cond:
            if episode != self.episode:
                return
            if alive:
                self._alive.add(name)
                child = self.children.get(name)
                if child and child.state in (ChildState.STARTING, ChildState.RESTARTING):
                    child.state = ChildState.READY
                    child.ready_at = child.last_beat = time.monotonic()  # the watchdog's baseline
            else:
                self._alive.discard(name)
            self._cond.notify_all()

    def _collect_status(self, inbox: Any) -> None:
        for status in inbox:  # until the bus closes
            with self._cond:
                child = self.children.get(status.service)
                if child and child.pid == status.pid:
                    child.last_beat = time.monotonic()
                    child.loop_age_s = status.loop_age_s
                if child and child.pid == status.pid and status.episode == self.episode:
                    child.status = {
                        "notes": status.notes,
                        "seq": status.seq,
                        "counters": status.counters,
                        "rejected": status.rejected,
                        "service_state": status.state,
                    }
                self._cond.notify_all()

    def _monitor_loop(self) -> None:
        """Every 0.1 s until shutdown: each child's next step (``decide``), carried out."""
        while not self._shutdown.wait(0.1):
            with self._cond:
                for child in self.children.values():
                    self._carry_out(child, time.monotonic())
                self._cond.notify_all()

    def _carry_out(self, child: Child, now: float) -> None:
        """Do what ``decide`` says for ``child`` at ``now``: respawn it, kill it as hung, wait
        for its last lines, or take its exit as its policy says."""
        code = child.proc.poll() if child.proc is not None else None
        output_open = child.forwarder is not None and child.forwarder.is_alive()
        d = decide(child, self.stack.policy(child.name), now, code, output_open)
        if d.act == Act.WAIT:
            return
        if d.act == Act.RESPAWN:
            child.restarts += 1
            self.log(f"[supervisor] restarting {child.name} (restart {child.restarts})")
            self._spawn(child)
            child.state = ChildState.RESTARTING
            return
        if d.act == Act.KILL:
            child.hung = d.why
            self.log(f"[supervisor] {child.name} is hung: {d.why}; killing it")
            assert child.proc is not None
            child.proc.kill()  # SIGKILL also ends a stopped process
            return
        if d.act == Act.DRAIN:
            child.drain_until = d.at
            return
        child.drain_until = None
        child.exit_code = code
        self._alive.discard(child.name)
        if d.act == Act.FAIL:
            child.state = ChildState.FAILED
            self.failure = d.why
            self.log(f"[supervisor] {self.failure}")
        elif d.act == Act.EXIT:
            child.state = ChildState.EXITED
            self.log(f"[supervisor] {child.name} exited ({d.why})")
        else:
            assert d.act == Act.RESTART and d.at is not None
            self.log(f"[supervisor] {child.name} died ({d.why}); restarting in {d.at - now:.1f} s")
            child.reason = d.why
            child.state = ChildState.RESTARTING
            child.restart_at = d.at

    # ------------------------------------------------------------------ status
    def table(self) -> list[dict[str, Any]]:
        """One row per service: name, pid, state, restarts, reason (of the last restart),
        exit_code, last seq, counters, rejected (malformed messages per key), notes."""
        with self._cond:
            return [
                {
                    "name": c.name,
                    "pid": c.pid,
                    "state": c.state.value,
                    "restarts": c.restarts,
                    "reason": c.reason,
                    "exit_code": c.exit_code,
                    "seq": c.status.get("seq"),
                    "counters": c.status.get("counters", {}),
                    "rejected": c.status.get("rejected", {}),
                    "notes": c.status.get("notes", {}),
                }
                for c in self.children.values()
            ]

    def _answer_status(self) -> bytes:
        return msgpack.packb(
            {
                "robot": self.robot,
                "scenario": self.scenario,
                "mode": self.config.run.mode,
                "cpu_latency": self.cpu_latency.status,
                "services": self.table(),
                "failure": self.failure,
            },
            use_bin_type=True,
        )

    def last_return(self, name: str) -> tuple[float | None, str | None]:
        """When the supervisor last saw ``name``'s liveliness token (monotonic; None before
        it restarted at least once) and why it had been restarted."""
        with self._cond:
            child = self.children[name]
            return (child.ready_at if child.restarts else None), child.reason

    def restarts(self) -> dict[str, int]:
        with self._cond:
            return {c.name: c.restarts for c in self.children.values()}


def recording_args(recording: Path) -> dict[str, list[str]]:
    """The services' arguments that tie a run to its recording: the recorder's file and a
    recording id kept across its restarts (so segments merge), and the simulator's state file
    beside it (so a restarted simulator resumes)."""
    return {
        "recorder": ["--output", str(recording), "--recording-id", str(uuid.uuid4())],
        "simulator": ["--state-file", str(recording.with_suffix(".sim-state"))],
    }


def add_profile_argument(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--profile",
        default=os.environ.get("VSERVO_PROFILE"),
        metavar="DIR",
        help="Zenoh profile: a folder with hub.json5 and service.json5, or a packaged one by "
        "name (multihost, secure) (default: this machine only)",
    )
