"""What every service process shares: command-line options, logging, the scenario, the bus,
signals, readiness and a periodic status heartbeat.

A service's ``main`` builds a ``Service`` and hands its loop to ``Service.run``. The loop
iterates over its input, ``for msg in service.each(inbox):``, as Zenoh's own examples do
(``for sample in subscriber:``): it wakes for each message, and SIGTERM/SIGINT close the
inboxes, which ends the iteration at once. A loop waiting for its input is idle; a loop that
took a message and has not come back for the next is busy, and how long it has been busy is
its sign of life: the heartbeat reports it (``Status.loop_age_s``), and the supervisor
restarts a service busy longer than the stack's ``watchdog_s`` (a deadlock, a blocking call)
or whose heartbeat stops (SIGSTOP). Exit codes: 0 clean stop, 1 crashed, 2 bad
configuration.

Episodes: a stack can serve one run after another without restarting its processes
(``deploy.supervisor``, the campaigns' stacks). The supervisor announces each run as an
``Episode``; a service ends its loop as it would on a shutdown (``loop_ending`` turns true, its
inboxes close), undeclares what the loop declared on the bus (subscriptions, queryables, its
liveliness token), and runs its loop again from the start with the episode's command line:
its scenario, its files, the episode's keys (``Keys.of_episode``). Everything a loop builds
it builds again, so a run on a served stack is the run a fresh stack would make.
"""

from __future__ import annotations

import argparse
import collections
import ctypes
import logging
import os
import shlex
import signal
import sys
import threading
import time
import tomllib
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import Future
from typing import Any, TypeVar, overload

from vservo.shared.bus import DEFAULT_ENDPOINT, Bus, BusConfig, BusError, Inbox
from vservo.shared.config import ConfigError, Scenario, load_scenario
from vservo.shared.messages import Episode, Message, MessageError, Status
from vservo.shared.topology import consumers, inputs

QUERY_TIMEOUT_S = 2.0  # how long one query waits for its answer
QUERY_RETRY_S = 0.1  # the least time between two queries of Service.fetch
HEARTBEAT_S = 1.0
REPORT_S = 0.1  # the least time between two statuses asked for by Service.report
CONSUMERS_TIMEOUT_S = 30.0
T = TypeVar("T")
MessageT = TypeVar("MessageT", bound=Message)
EXIT_CRASH, EXIT_CONFIG = 1, 2


def parse_overrides(items: Sequence[str]) -> dict[str, dict[str, Any]]:
    """``["run.mode=\\"realtime\\"", "run.max_iterations=5"]`` → ``{"run": {...}}``; values
    are TOML. Raises ``ConfigError``."""
    out: dict[str, dict[str, Any]] = collections.defaultdict(dict)
    for item in items:
        name, sep, value = item.partition("=")
        section, dot, field = name.strip().partition(".")
        if not sep or not dot or not field:
            raise ConfigError(f"--set {item!r}: expected section.field=value")
        try:
            out[section][field] = tomllib.loads(f"v = {value}")["v"]
        except tomllib.TOMLDecodeError as exc:
            raise ConfigError(f"--set {item!r}: value is not TOML ({exc})") from None
    return dict(out)


def add_bus_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--robot",
        default=os.environ.get("VSERVO_ROBOT", "robot0"),
        help="namespace chunk: keys live under vservo/<robot>/ (default robot0)",
    )
    parser.add_argument(
        "--connect",
        action="append",
        default=[],
        help=f"Zenoh endpoint to connect to (repeatable; default {DEFAULT_ENDPOINT})",
    )
    parser.add_argument(
        "--listen",
        action="append",
        default=[],
        help="Zenoh endpoint to listen on as well, making this process a peer (repeatable; "
        "default: none, a client of the hub, or as the --zenoh-config file says)",
    )
    parser.add_argument(
        "--zenoh-config",
        default=None,
        help="Zenoh JSON5 file, e.g. a profile's service.json5 (deploy/zenoh/)",
    )


def bus_config_from(
    args: argparse.Namespace, name: str, *, default_connect: bool = True
) -> BusConfig:
    """The bus of a process started with ``add_bus_arguments``; ``name`` is its identity
    (``${NAME}`` in a profile file)."""
    connect = tuple(args.connect) or (
        (os.environ.get("VSERVO_ENDPOINT", DEFAULT_ENDPOINT),) if default_connect else ()
    )
    return BusConfig(
        robot=args.robot,
        listen=tuple(args.listen) or None,
        connect=connect,
        config_file=args.zenoh_config,
        name=name,
    )


def _summed(counts: Iterator[dict[str, int]]) -> dict[str, int]:
    total: collections.Counter[str] = collections.Counter()
    for c in counts:
        total.update(c)
    return dict(total)


def setup_logging(name: str) -> logging.Logger:
    logging.basicConfig(
        level=os.environ.get("VSERVO_LOG_LEVEL", "INFO"),
        format="%(levelname)s %(name)s: %(message)s",
        stream=sys.stderr,
    )
    return logging.getLogger(f"vservo.{name}")


_PR_SET_PDEATHSIG = 1


def die_with_parent() -> None:
    """Ask the kernel for SIGTERM when the parent process (the supervisor) dies, and stop
    at once if it is already gone. Done by the service itself at start: setting it from the
    supervisor between fork and exec could hang the child (see deploy/supervisor.py)."""
    parent = os.getppid()
    try:
        libc = ctypes.CDLL("libc.so.6", use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGTERM)
    except (OSError, AttributeError):
        return
    if os.getppid() != parent:  # the parent died before the request took effect
        os.kill(os.getpid(), signal.SIGTERM)


class SignalLatch:
    """SIGINT/SIGTERM → ``on_signal(signum)`` called once, from a watcher thread.

    A signal handler must take no lock, because the code it interrupts may hold it:
    ``Event.set()`` and logging both lock, so a second SIGTERM arriving inside the first
    handler's ``Event.set()`` would deadlock the service. The Python handler here only writes
    an attribute. The watcher thread blocks on a pipe into which the interpreter's C-level
    handler writes each signal's number (``signal.set_wakeup_fd``, the self-pipe idiom), so it
    wakes at once even when the main thread is parked in native code, where the Python handler
    would not run until it returns (a service whose supervisor was SIGKILLed, its Zenoh router
    gone with it, would otherwise miss the parent-death SIGTERM and live on). The signal's
    number comes from the byte itself, so the watcher never waits for the
    Python handler; a burst of signals fills the pipe and the rest are dropped, not nested.
    ``received`` is readable at any time."""

    def __init__(self, on_signal: Callable[[int], None]) -> None:
        self.received: int | None = None
        self._on_signal = on_signal
        self._read_fd, self._write_fd = os.pipe()
        os.set_blocking(self._write_fd, False)

    def _handler(self, signum: int, _frame: object) -> None:
        if self.received is None:
            self.received = signum

    def _watch(self) -> None:
        # The interpreter's C-level handler writes the signal's number here at once
        # (set_wakeup_fd), even while the main thread is parked in native code and the
        # Python handler cannot run yet.
        signum = os.read(self._read_fd, 1)[0]
        if self.received is None:
            self.received = signum
        self._on_signal(self.received)

    def install(self) -> None:
        signal.signal(signal.SIGTERM, self._handler)
        signal.signal(signal.SIGINT, self._handler)
        signal.set_wakeup_fd(self._write_fd, warn_on_full_buffer=False)
        threading.Thread(target=self._watch, name="signals", daemon=True).start()


class EpisodeSwitch:
    """A service's side of episodes: the newest announcement it heard for it, and the switch
    from the episode whose loop ended to the next (``Keys.of_episode``). ``current`` is the
    episode the service runs (0: none announced yet)."""

    def __init__(self, name: str, current: int) -> None:
        self.name = name
        self.current = current
        self._cond = threading.Condition()
        self._next: tuple[int, str] | None = None  # (episode, its command line) announced
        self._shutdown = False

    def heard(self, ep: Episode) -> bool:
        """An announcement; True if the running loop must end: a newer episode for this
        service (to run it), or an idle one (no command line) for this episode or an older one
        (to idle)."""
        line = ep.args.get(self.name)
        if line is None:
            return False
        with self._cond:
            newest = max(self.current, self._next[0] if self._next else 0)
            if line and ep.seq > newest:
                self._next = (ep.seq, line)
            elif not line and ep.seq >= newest:
                self._next = None
            else:
                return False
            self._cond.notify_all()
            return True

    @property
    def pending(self) -> bool:
        """An episode is announced that the service has not begun."""
        with self._cond:
            return self._next is not None

    def take(self, begin: Callable[[], None]) -> tuple[int, str] | None:
        """Wait for the next episode (or the shutdown: None); ``begin()`` runs under the lock
        that ``heard`` takes, so an announcement that comes as it is taken ends the new loop
        rather than being lost."""
        with self._cond:
            self._cond.wait_for(lambda: self._next is not None or self._shutdown)
            if self._shutdown or self._next is None:
                return None
            nxt, self._next = self._next, None
            self.current = nxt[0]
            begin()
            return nxt

    def shut_down(self) -> None:
        with self._cond:
            self._shutdown = True
            self._cond.notify_all()


class LoopLiveness:
    """How long a service's loop has been busy: since it last waited for input or checked
    ``Service.loop_ending`` on its own thread (0 while it waits). The heartbeat reports it
    (``Status.loop_age_s``) for the supervisor's watchdog."""

    def __init__(self) -> None:
        self.thread: int | None = None  # the loop's thread, while it runs
        self.seen: float | None = None  # monotonic time the loop last checked in
        self.idle = False  # the loop is waiting for its input

    def check_in(self) -> None:
        self.seen = time.monotonic()

    def check_in_from_loop(self) -> None:
        """A check-in, if made on the loop's own thread."""
        if threading.get_ident() == self.thread:
            self.seen = time.monotonic()

    def age_s(self, ready: bool) -> float:
        seen = self.seen
        if seen is None or not ready or self.idle:
            return 0.0
        return max(0.0, time.monotonic() - seen)


class Service:
    """One service process. ``counters`` are reported in the heartbeat, with the bus's
    ``inbox_queued``/``inbox_dropped``; ``seq`` is the last tick handled."""

    def __init__(
        self,
        name: str,
        argv: Sequence[str] | None = None,
        extra_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
    ) -> None:
        self.name = name
        parser = argparse.ArgumentParser(prog=f"python -m vservo.services.{name}")
        parser.add_argument(
            "--scenario", required=True, help="the scenario TOML file (the supervisor passes it)"
        )
        parser.add_argument(
            "--set",
            action="append",
            default=[],
            metavar="SECTION.FIELD=VALUE",
            help="override a scenario field (TOML value)",
        )
        parser.add_argument(
            "--episode",
            type=int,
            default=0,
            help="the supervisor's episode this process starts in (a restart during one)",
        )
        add_bus_arguments(parser)
        if extra_arguments:
            extra_arguments(parser)
        self._parser = parser
        self.args = parser.parse_args(argv)
        self.log = setup_logging(name)
        self._loop_end = threading.Event()  # the loop is asked to end: shutdown, an episode
        self._shutdown = threading.Event()  # the process is asked to end
        self._report = threading.Event()  # a status is wanted before the next heartbeat
        self.episode = self.args.episode
        self._switch = EpisodeSwitch(name, self.episode)
        self._signals = SignalLatch(self._on_signal)
        self.counters: collections.Counter[str] = collections.Counter()
        self.notes: dict[str, str] = {}  # conditions reported in the status (Status.notes)
        self._liveness = LoopLiveness()
        self._inboxes: list[Inbox[Any]] = []  # closed when the service stops
        self.seq = 0
        self.state = "starting"
        self.scenario: Scenario | None = None
        self.bus = Bus(bus_config_from(self.args, name))
        self.bus.keys = self.bus.keys.of_episode(self.episode)
        self._joined: list[Bus] = []  # further networks (a ROS 2 graph's router), see join

    def join(self, endpoint: str) -> Bus:
        """Open a second session, a client of the router at ``endpoint`` (another network:
        a ROS 2 graph's ``rmw_zenohd``). Its rejected samples and inboxes count in this
        service's status; it closes with the service. An empty ``endpoint`` is this
        service's own network: its bus."""
        if not endpoint:
            return self.bus
        bus = Bus(BusConfig(robot=self.bus.config.robot, connect=(endpoint,), name=self.name))
        bus.open()
        self._joined.append(bus)
        return bus

    def _on_signal(self, signum: int) -> None:
        self.log.info("received %s, shutting down", signal.Signals(signum).name)
        self.shut_down()

    def shut_down(self) -> None:
        """Ask the process to end: its loop ends (``loop_ending`` turns true, every inbox the
        loop iterates closes) and no episode follows."""
        self._shutdown.set()
        self._report.set()
        self._end_loop()
        self._switch.shut_down()

    def _end_loop(self) -> None:
        self._loop_end.set()
        for inbox in list(self._inboxes):
            inbox.close()

    def _on_episode(self, ep: Episode) -> None:
        if self._switch.heard(ep):
            self._end_loop()

    def _listen_for_episodes(self, inbox: Inbox[Episode]) -> None:
        """Episode announcements, and first the current one (a process started during an
        episode, or just before it was announced, so that it missed it)."""
        current = self.ask(self.bus.keys.episodes, Episode.decode, "episode")
        if current is not None:
            self._on_episode(current)
        for ep in inbox:  # until the bus closes
            self._on_episode(ep)

    def _between_episodes(self) -> tuple[int, str] | None:
        """After the loop ended: the next episode to run, waiting while idle; None if the
        process is to end, or its loop ended on its own (its work done)."""
        if self._shutdown.is_set() or not self._loop_end.is_set():
            return None
        if not self._switch.pending:
            self.state = "idle"
            self._publish_status()
        self._liveness.idle = True
        try:
            return self._switch.take(begin=self._loop_end.clear)
        finally:
            self._liveness.idle = False

    def _begin(self, episode: int, line: str) -> None:
        """Start ``episode`` with its command line: its scenario, files and keys; the loop's
        counters and notes start again. ``ConfigError`` for a scenario it cannot run."""
        args = self._parser.parse_args(shlex.split(line))
        self.scenario = _scenario_of(args)
        self.args, self.episode = args, episode
        self.bus.keys = self.bus.keys.of_episode(episode)
        self.counters.clear()
        self.notes.clear()
        self._inboxes = []
        self.seq, self.state, self._liveness.seen = 0, "starting", None
        self.log.info("episode %d: %s", episode, args.scenario)
        self._publish_status()

    @overload
    def each(self, inbox: Inbox[T]) -> Iterator[T]: ...

    @overload
    def each(self, inbox: Inbox[T], timeout: Callable[[], float]) -> Iterator[T | None]: ...

    def each(
        self, inbox: Inbox[T], timeout: Callable[[], float] | None = None
    ) -> Iterator[T | None]:
        """The messages of ``inbox`` as they come, until the loop ends (which closes the
        inbox). With ``timeout`` (seconds, asked before each wait), None comes whenever that
        long passes without a message: a loop with deadlines of its own (a tick, a flush)."""
        self._inboxes.append(inbox)
        if self.loop_ending:
            inbox.close()
        while not self.loop_ending:
            self._liveness.idle = True
            try:
                msg = inbox.get(None if timeout is None else max(0.0, timeout()))
            finally:
                self._liveness.idle = False
                self._liveness.check_in()
            if inbox.closed or self.loop_ending:
                return
            if msg is not None or timeout is not None:
                yield msg

    def inbox(self, depth: int, max_bytes: int | None = None) -> Inbox[Any]:
        """One inbox of everything this service subscribes to (``shared.topology.FLOW``)."""
        keys = inputs(self.bus.keys, self.name)
        return self.bus.subscribe(keys, depth=depth, max_bytes=max_bytes)

    def wait_for_consumers(self, output: str, among: Sequence[str]) -> None:
        """Wait (until the loop ends, at most ``CONSUMERS_TIMEOUT_S``) until the services of
        ``among`` that subscribe to ``output`` are up: do not publish into the void. Something
        lost while they link up is re-sent by the caller."""
        names = consumers(output, tuple(among))
        missing = self.bus.wait_alive(names, CONSUMERS_TIMEOUT_S, stop=lambda: self.loop_ending)
        if missing and not self.loop_ending:
            self.log.warning("%s not up yet; publishing anyway", ", ".join(sorted(missing)))

    def wait_for_loop_end(self) -> None:
        """Idle until the loop is asked to end (a loop whose work is done)."""
        self._liveness.idle = True
        try:
            self._loop_end.wait()
        finally:
            self._liveness.idle = False

    @property
    def loop_ending(self) -> bool:
        """True once the loop is asked to end (the process shuts down, or an episode ends).
        Asked from the loop's thread, it also marks the loop as alive (``Status.loop_age_s``):
        a loop with no inbox (a start-up wait) checks it."""
        self._liveness.check_in_from_loop()
        return self._signals.received is not None or self._loop_end.is_set()

    def loop_age_s(self) -> float:
        """Seconds the loop has been busy since it last waited for input or checked
        ``loop_ending`` (0 while it waits, and until it is ready)."""
        return self._liveness.age_s(self.state == "ready")

    def ready(self) -> None:
        """Declare the liveliness token: the supervisor starts the next service on it."""
        self.bus.declare_alive(self.name)
        self._liveness.check_in()  # what came before (a compile, a render) is start-up
        self.state = "ready"
        self._publish_status()
        self.log.info("ready")

    def _publish_status(self) -> None:
        buses = [self.bus, *self._joined]
        status = Status(
            seq=self.seq,
            stamp=time.time(),
            service=self.name,
            pid=os.getpid(),
            state=self.state,
            counters={**self.counters, **_summed(b.inbox_stats() for b in buses)},
            rejected=_summed(b.rejected() for b in buses),
            loop_age_s=self.loop_age_s(),
            notes=dict(self.notes),
            episode=self.episode,
        )
        self._status_pub.put(status)

    def report(self) -> None:
        """Publish the status soon (within ``REPORT_S``, at most that often) rather than at
        the next heartbeat: progress that someone waits for (the recorder catching up with
        the last frame of a run)."""
        self._report.set()

    def _heartbeat(self) -> None:
        while not self._shutdown.is_set():
            asked = self._report.wait(HEARTBEAT_S)
            if self._shutdown.is_set():
                return
            self._report.clear()
            try:
                self._publish_status()
            except Exception as exc:  # the session may be closing
                self.log.debug("status not published: %s", exc)
            if asked:
                self._shutdown.wait(REPORT_S)

    def run(self, loop: Callable[[Service], None]) -> int:
        """Load the scenario, open the bus, run ``loop(self)`` until it returns or a signal
        asks the process to end, and again for every episode announced; return the process
        exit code."""
        self._signals.install()
        die_with_parent()
        try:
            self.scenario = _scenario_of(self.args)
            if self.episode:  # restarted during an episode
                self.log.info("episode %d: %s", self.episode, self.args.scenario)
        except ConfigError as exc:
            self.log.error("%s", exc)
            return EXIT_CONFIG
        try:
            self.bus.open()
        except BusError as exc:  # the hub may be down for a moment: worth a restart
            self.log.error("%s", exc)
            return EXIT_CRASH
        try:
            with self.bus:
                self._status_pub = self.bus.publisher(self.bus.keys.status(self.name))
                beat = threading.Thread(target=self._heartbeat, name="heartbeat", daemon=True)
                beat.start()
                episodes = self.bus.subscribe({self.bus.keys.episodes: Episode}, depth=16)
                threading.Thread(
                    target=self._listen_for_episodes,
                    args=(episodes,),
                    name="episodes",
                    daemon=True,
                ).start()
                self._liveness.thread = threading.get_ident()
                try:
                    while True:
                        mark = self.bus.mark()
                        try:
                            loop(self)
                        finally:
                            for joined in self._joined:
                                joined.close()
                            self._joined.clear()
                            self.bus.release(mark)
                        if (nxt := self._between_episodes()) is None:
                            break
                        self._begin(*nxt)
                finally:
                    self._liveness.thread = None
                    self.state = "stopping"
                    self.shut_down()
                    try:
                        self._publish_status()
                    except Exception:  # shutting down: the status is best effort
                        pass
                    beat.join(timeout=2 * HEARTBEAT_S)
        except ConfigError as exc:  # the scenario asks for what cannot be: no restart helps
            self.log.error("%s", exc)
            return EXIT_CONFIG
        except Exception:
            self.log.exception("crashed")
            return EXIT_CRASH
        self.log.info("stopped")
        return 0

    def ask(self, key: str, decode: Callable[[bytes], T], what: str) -> T | None:
        """One query on ``key``: its first answer decoded, or None if none came within
        ``QUERY_TIMEOUT_S`` or it was malformed (then logged and counted as ``bad_<what>``)."""
        payload = self.bus.query(key, timeout=QUERY_TIMEOUT_S)
        if payload is None:
            return None
        try:
            return decode(payload)
        except MessageError as exc:  # a bad answer: the caller may ask again
            self.counters[f"bad_{what}"] += 1
            self.log.warning("ignored a malformed %s: %s", what, exc)
            return None

    def fetch(
        self, key: str, decode: Callable[[bytes], T], what: str, deadline_s: float | None = None
    ) -> T | None:
        """``ask`` until an answer comes, the service stops or ``deadline_s`` passes, at most
        once every ``QUERY_RETRY_S``. A key that nobody serves yet is answered at once with
        nothing: asked in a tight loop, thousands of queries a second flood the hub until it
        admits no new session."""
        end = None if deadline_s is None else time.monotonic() + deadline_s
        while not self.loop_ending and (end is None or time.monotonic() < end):
            asked = time.monotonic()
            answer = self.ask(key, decode, what)
            if answer is not None:
                return answer
            self._loop_end.wait(max(0.0, QUERY_RETRY_S - (time.monotonic() - asked)))
        return None

    def fetch_later(self, key: str, decode: Callable[[bytes], T], what: str) -> Future[T | None]:
        """``fetch`` on a thread of its own: the loop goes on with its input meanwhile."""
        future: Future[T | None] = Future()
        threading.Thread(
            target=lambda: future.set_result(self.fetch(key, decode, what)),
            name=f"fetch-{what}",
            daemon=True,
        ).start()
        return future

    def require_scenario(self) -> Scenario:
        if self.scenario is None:
            raise RuntimeError("the scenario is loaded by run()")
        return self.scenario


def _scenario_of(args: argparse.Namespace) -> Scenario:
    """The scenario a service's command line names, with its ``--set`` overrides."""
    scenario = load_scenario(args.scenario)
    overrides = parse_overrides(args.set)
    return scenario.with_overrides(**overrides) if overrides else scenario


def service_main(
    name: str,
    loop: Callable[[Service], None],
    extra_arguments: Callable[[argparse.ArgumentParser], None] | None = None,
) -> None:
    """Entry point of ``python -m vservo.services.<name>``."""
    raise SystemExit(Service(name, extra_arguments=extra_arguments).run(loop))
