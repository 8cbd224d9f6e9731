"""The message bus: the only module that imports zenoh.

Topology: one process hosts the network — the supervisor (or a test) listens on the stack's
endpoint, by default ``tcp/127.0.0.1:7447``, as a Zenoh router run in-process — and every other
session (services, tools) is a client connected to it. Every message passes the router, so a
subscription declared before a liveliness token is in place for every publisher once the
token is seen: no peer mesh to link up, nothing lost while it does. Multicast scouting is off
and nothing listens beyond 127.0.0.1 unless an endpoint or a profile says so. A profile
(``deploy/zenoh/<name>/``: ``hub.json5`` for the hosting process, ``service.json5`` for all
others) sets the same roles from files: for several hosts, TLS and access control
(``docs/operations.md``).

Receiving: a subscription delivers decoded messages into an ``Inbox``, a bounded thread-safe
queue filled directly on Zenoh's network thread, read as ``for msg in inbox:`` until it is
closed (``Service.each`` closes a service's inboxes when it stops). ``depth=1`` is
latest-wins (images); larger depths are FIFO that drop the oldest when full, counted. A
payload that fails to decode is dropped, logged (rate-limited) and counted per key — it never
reaches the service loop.
"""

from __future__ import annotations

import collections
import json
import logging
import re
import threading
import time
from collections.abc import Callable, Iterable, Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Generic, TypeVar

import zenoh

from vservo.shared.keys import Keys
from vservo.shared.messages import Message, MessageError

DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
HUB_BLOCK_WAIT_US = 1_000_000  # see BusConfig.to_zenoh

log = logging.getLogger("vservo.bus")
MessageT = TypeVar("MessageT", bound=Message)
T = TypeVar("T")
# How a subscription turns a sample into a message: (the sample's key expression, payload,
# attachment or None) -> message, raising MessageError for anything malformed.
Decode = Callable[[str, bytes, bytes | None], T]


class BusError(RuntimeError):
    """A Zenoh configuration file that cannot be read or that Zenoh refuses, or a session
    that cannot open (Zenoh's own message, as it is)."""


def load_zenoh_file(path: str | Path, name: str) -> zenoh.Config:
    """A Zenoh JSON5 file with ``${DIR}`` replaced by the file's folder (absolute) and
    ``${NAME}`` by this process's identity (its service name, ``supervisor`` or
    ``operator``), then ``${FILE:relative/path}`` by that file's contents (a password):
    one file serves every service of a profile, each with its own certificate and login.
    Raises ``BusError``."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise BusError(f"{p}: cannot read ({exc})") from None
    folder = p.resolve().parent
    text = text.replace("${DIR}", str(folder)).replace("${NAME}", name)

    def contents(match: re.Match[str]) -> str:
        secret = folder / match.group(1)
        try:
            return json.dumps(secret.read_text(encoding="utf-8").strip())[1:-1]
        except OSError as exc:
            raise BusError(f"{p}: needs {secret} ({exc.strerror})") from None

    text = re.sub(r"\$\{FILE:([^}]+)\}", contents, text)
    try:
        return zenoh.Config.from_json5(text)
    except Exception as exc:  # zenoh raises its own ZError
        raise BusError(f"{p}: {exc}") from None


@dataclass(frozen=True)
class BusConfig:
    """How a process joins the bus.

    ``listen``/``connect``: Zenoh endpoints such as ``tcp/127.0.0.1:7447``. ``robot``: the
    namespace chunk of ``vservo/<robot>/…``. ``config_file``: an optional Zenoh JSON5 file
    (a profile's ``hub.json5`` or ``service.json5``, see ``deploy/zenoh/``) applied first;
    ``listen``/``connect`` given here then replace the file's. Without a file the role
    follows the endpoints: listening only — the hub, a router; connecting only — a client;
    both — a peer. ``name``: this process's identity, ``${NAME}`` in the file. Multicast
    scouting is always off: vservo sessions find each other through the endpoints given.
    """

    robot: str = "robot0"
    listen: tuple[str, ...] | None = None
    connect: tuple[str, ...] = ()
    config_file: str | None = None
    name: str = "operator"

    def to_zenoh(self) -> zenoh.Config:
        if self.config_file:
            conf = load_zenoh_file(self.config_file, self.name)
        else:
            conf = zenoh.Config()
            conf.insert_json5("mode", json.dumps(self.mode))
            conf.insert_json5("scouting/gossip/enabled", "false")
        conf.insert_json5("scouting/multicast/enabled", "false")
        if self.mode == "router":
            # A client that stops reading (a hung service) fills the hub's queue towards it;
            # a reliable message for it then blocks the hub's routing until this wait ends
            # and the link is closed. Zenoh's 5 s stalled every stream, heartbeats too, for
            # 5 s, so that the watchdog took a healthy service for hung as well; 1 s stays
            # under the watchdog and still gives a slow reader (the niced recorder under
            # load) a second. The supervisor's watchdog restarts the hung service.
            conf.insert_json5(
                "transport/link/tx/queue/congestion_control/block/wait_before_close",
                str(HUB_BLOCK_WAIT_US),
            )
        if self.listen is not None:
            conf.insert_json5("listen/endpoints", json.dumps(list(self.listen)))
        elif not self.config_file:
            conf.insert_json5("listen/endpoints", "[]")
        if self.connect or not self.config_file:
            conf.insert_json5("connect/endpoints", json.dumps(list(self.connect)))
        return conf

    @property
    def mode(self) -> str:
        """``router``, ``client`` or ``peer``: from the file, else from the endpoints."""
        if not self.config_file:
            if self.listen and not self.connect:
                return "router"
            return "peer" if self.listen else "client"
        raw = json.loads(load_zenoh_file(self.config_file, self.name).get_json("mode") or "null")
        return raw if isinstance(raw, str) else "peer"


class _RateLimitedLog:
    """At most ``per_second`` lines a second; the rest are summarised in the next line."""

    def __init__(self, per_second: float = 5.0) -> None:
        self._interval = 1.0 / per_second
        self._last = 0.0
        self._skipped = 0
        self._lock = threading.Lock()

    def warning(self, text: str) -> None:
        with self._lock:
            now = time.monotonic()
            if now - self._last < self._interval:
                self._skipped += 1
                return
            skipped, self._skipped, self._last = self._skipped, 0, now
        suffix = f" (+{skipped} more dropped since the last line)" if skipped else ""
        log.warning("%s%s", text, suffix)


class Inbox(Generic[T]):
    """A bounded queue of decoded messages from one or more keys.

    ``depth`` 1 keeps only the latest message. ``max_bytes`` also bounds the payload bytes
    held (large messages — images — would otherwise make a deep FIFO hold hundreds of MB);
    the oldest messages go first. Iterating waits for each message and ends once the inbox
    is closed; what is still queued then stays for ``drain``. ``received``/``rejected``/
    ``overflow`` count per key: decoded, malformed, and dropped (under the dropped message's
    key) because the consumer was behind.
    """

    def __init__(self, depth: int, max_bytes: int | None = None) -> None:
        if depth < 1:
            raise ValueError("inbox depth must be at least 1")
        if max_bytes is not None and max_bytes < 1:
            raise ValueError("inbox max_bytes must be at least 1")
        self._depth = depth
        self._max_bytes = max_bytes
        self._items: collections.deque[tuple[str, T, int]] = collections.deque()
        self._bytes = 0
        self._closed = False
        self._cond = threading.Condition()
        self.received: collections.Counter[str] = collections.Counter()
        self.rejected: collections.Counter[str] = collections.Counter()
        self.overflow: collections.Counter[str] = collections.Counter()
        self._log = _RateLimitedLog()

    def _deliver(
        self, key: str, decode: Decode[T], sample_key: str, payload: bytes, attachment: bytes | None
    ) -> None:
        try:
            msg = decode(sample_key, payload, attachment)
        except MessageError as exc:
            with self._cond:
                self.rejected[key] += 1
            self._log.warning(f"dropped malformed message on {key}: {exc}")
            return
        self.put(key, msg, len(payload))

    def put(self, key: str, msg: T, size: int = 0) -> None:
        """Queue ``msg`` (of ``size`` bytes) as received on ``key``, dropping the oldest
        beyond ``depth`` or ``max_bytes``: what a subscription does, for a source that is
        not one (a camera device's thread)."""
        with self._cond:
            while self._items and (
                len(self._items) >= self._depth
                or (self._max_bytes is not None and self._bytes + size > self._max_bytes)
            ):
                old_key, _, old_size = self._items.popleft()
                self._bytes -= old_size
                self.overflow[old_key] += 1
            self._items.append((key, msg, size))
            self._bytes += size
            self.received[key] += 1
            self._cond.notify_all()

    def get(self, timeout: float | None) -> T | None:
        """The oldest queued message, waiting at most ``timeout`` seconds (None: until one
        comes); None on timeout or once the inbox is closed."""
        with self._cond:
            self._cond.wait_for(lambda: bool(self._items) or self._closed, timeout=timeout)
            if self._closed or not self._items:
                return None
            _, msg, size = self._items.popleft()
            self._bytes -= size
            return msg

    def __iter__(self) -> Iterator[T]:
        """Every message as it comes, until the inbox is closed."""
        while (msg := self.get(None)) is not None:
            yield msg

    def close(self) -> None:
        """End every wait and iteration on this inbox, now and later (messages that still
        arrive are counted and queued, for ``drain``)."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    @property
    def closed(self) -> bool:
        return self._closed

    def drain(self) -> list[T]:
        """Everything queued now, oldest first, without waiting."""
        with self._cond:
            items = [msg for _, msg, _ in self._items]
            self._items.clear()
            self._bytes = 0
            return items

    def rejected_total(self) -> dict[str, int]:
        with self._cond:
            return dict(self.rejected)

    def queued(self) -> int:
        """Messages waiting to be taken now (at most ``depth``, ``max_bytes`` in all)."""
        with self._cond:
            return len(self._items)

    def overflow_total(self) -> int:
        with self._cond:
            return sum(self.overflow.values())


class Publisher:
    """Publishes messages on one key. ``latest=True`` (images): congestion control DROP, so a
    slow subscriber never stalls the publisher; otherwise BLOCK and express (commands).

    Messages go out with ``session.put``, not through a declared Zenoh publisher: a declared
    publisher filters on the writer's side by the subscriptions it has heard of, and until
    the router's answer arrives it drops what it is given (a camera's first image was lost so
    under load). ``has_subscribers``/``wait_for_subscribers`` declare a publisher for the
    matching status only when asked (tests and tools).
    """

    def __init__(self, session: zenoh.Session, key: str, *, latest: bool) -> None:
        self.key = key
        self._session = session
        self._qos: dict[str, Any] = (
            {"congestion_control": zenoh.CongestionControl.DROP}
            if latest
            else {"congestion_control": zenoh.CongestionControl.BLOCK, "express": True}
        )
        self._matcher: Any = None
        self.published = 0

    def put(self, msg: Message) -> None:
        self._session.put(self.key, msg.encode(), **self._qos)
        self.published += 1

    def put_bytes(self, payload: bytes, attachment: bytes | None = None) -> None:
        """Raw bytes with an optional attachment: another wire format (ROS 2's CDR), or what
        no encoder would make (tests)."""
        self._session.put(self.key, payload, attachment=attachment, **self._qos)
        self.published += 1

    def _matching(self) -> Any:
        if self._matcher is None:
            self._matcher = self._session.declare_publisher(self.key, **self._qos)
        return self._matcher

    def close(self) -> None:
        if self._matcher is not None:
            try:
                self._matcher.undeclare()
            except Exception:  # already gone with its session
                pass
            self._matcher = None

    def has_subscribers(self) -> bool:
        status = self._matching().matching_status
        return bool(getattr(status, "matching", status))

    def wait_for_subscribers(self, timeout: float) -> bool:
        """Wait until some subscriber matches this key, at most ``timeout`` seconds."""
        deadline = time.monotonic() + timeout
        event = threading.Event()

        def on_change(status: zenoh.MatchingStatus) -> None:
            if status.matching:
                event.set()

        listener = self._matching().declare_matching_listener(
            zenoh.handlers.Callback(on_change, indirect=False)
        )
        try:
            while not self.has_subscribers():
                remaining = deadline - time.monotonic()
                if remaining <= 0:
                    return False
                event.wait(min(remaining, 0.05))
            return True
        finally:
            listener.undeclare()


def _new(now: list[Any], then: list[Any]) -> list[Any]:
    """The items of ``now`` that were not in ``then`` (by identity)."""
    old = {id(x) for x in then}
    return [x for x in now if id(x) not in old]


class Bus:
    """A Zenoh session plus vservo's typed helpers; use as a context manager."""

    def __init__(self, config: BusConfig) -> None:
        self.config = config
        self.keys = Keys(config.robot)
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._publishers: list[Publisher] = []
        self._inboxes: list[Inbox[Any]] = []

    def __enter__(self) -> Bus:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def open(self) -> None:
        """Open the session; ``BusError`` with Zenoh's message when it refuses the
        configuration or cannot listen or connect as asked. Opening an open bus does
        nothing."""
        if self._session is not None:
            return
        conf = self.config.to_zenoh()
        try:
            self._session = zenoh.open(conf)
        except Exception as exc:  # zenoh raises its own ZError
            raise BusError(f"cannot open the Zenoh session: {exc}") from None

    def close(self) -> None:
        """Close the session; every inbox closes with it (their iterations end)."""
        self.release(([], [], []))
        if self._session is not None:
            self._session.close()
            self._session = None

    def undeclare(self, entity: Any) -> None:
        """Undeclare one subscription, queryable or token of this bus now (one already gone
        with its session is just forgotten)."""
        try:
            entity.undeclare()
        except Exception:  # already gone with its session
            pass
        self._declared.remove(entity)

    def mark(self) -> tuple[list[Any], ...]:
        """What is declared now; ``release`` undeclares everything declared since."""
        return list(self._declared), list(self._publishers), list(self._inboxes)

    def release(self, mark: tuple[list[Any], ...]) -> None:
        """Close the inboxes, publishers, subscriptions, queryables and tokens declared since
        ``mark``, newest first (the services of a stack between two episodes)."""
        declared, publishers, inboxes = mark
        for inbox in _new(self._inboxes, inboxes):
            inbox.close()
            self._inboxes.remove(inbox)
        for pub in _new(self._publishers, publishers):
            pub.close()
            self._publishers.remove(pub)
        for entity in reversed(_new(self._declared, declared)):
            self.undeclare(entity)

    @property
    def session(self) -> zenoh.Session:
        if self._session is None:
            raise RuntimeError("the bus is not open")
        return self._session

    def publisher(self, key: str, *, latest: bool = False) -> Publisher:
        pub = Publisher(self.session, key, latest=latest)
        self._publishers.append(pub)
        return pub

    def subscribe(
        self, decoders: Mapping[str, type[MessageT]], *, depth: int, max_bytes: int | None = None
    ) -> Inbox[MessageT]:
        """One inbox fed by every key in ``decoders`` ({key: message class})."""

        def of(cls: type[MessageT]) -> Decode[MessageT]:
            return lambda _key, payload, _attachment: cls.decode(payload)

        return self.subscribe_raw(
            {key: of(cls) for key, cls in decoders.items()}, depth=depth, max_bytes=max_bytes
        )

    def subscribe_raw(
        self,
        decoders: Mapping[str, Decode[T]],
        *,
        depth: int,
        max_bytes: int | None = None,
        into: Inbox[Any] | None = None,
    ) -> Inbox[T]:
        """One inbox fed by every key expression in ``decoders`` ({key expression: decode}),
        each sample decoded from its own key, payload and attachment (another wire format).
        ``into``: an inbox that already exists (another session's: one loop hears both),
        instead of a new one of ``depth`` and ``max_bytes``.

        A client decodes on Zenoh's network thread, which serves only it. The hub decodes on
        a thread of its own (Zenoh's indirect callback): its network threads route every
        service's messages, and a decode waiting for the GIL held them all up (1 ms per
        hop on the way from the camera to the command, measured)."""
        inbox: Inbox[T] = Inbox(depth, max_bytes) if into is None else into
        indirect = self.config.mode == "router"
        for key, decode in decoders.items():

            def deliver(sample: zenoh.Sample, key: str = key, decode: Decode[T] = decode) -> None:
                attachment = sample.attachment
                inbox._deliver(
                    key,
                    decode,
                    str(sample.key_expr),
                    sample.payload.to_bytes(),
                    None if attachment is None else attachment.to_bytes(),
                )

            sub = self.session.declare_subscriber(
                key, zenoh.handlers.Callback(deliver, indirect=indirect)
            )
            self._declared.append(sub)
        if into is None:  # counted in the status once, by the session that made it
            self._inboxes.append(inbox)
        return inbox

    @property
    def zid(self) -> str:
        """This session's Zenoh id, as Zenoh prints it (lowercase hex)."""
        return str(self.session.info.zid())

    def declare_token(self, key: str) -> None:
        """Declare a liveliness token on ``key`` for as long as the bus is open (another
        protocol's graph: ROS 2's ``@ros2_lv/…``)."""
        self._declared.append(self.session.liveliness().declare_token(key))

    def rejected(self) -> dict[str, int]:
        """Malformed payloads dropped so far, per key, over all inboxes."""
        total: collections.Counter[str] = collections.Counter()
        for inbox in self._inboxes:
            total.update(inbox.rejected_total())
        return dict(total)

    def inbox_stats(self) -> dict[str, int]:
        """Over all inboxes: ``inbox_queued`` messages waiting now, ``inbox_dropped`` so far
        because the consumer was behind (for a latest-wins inbox: frames skipped)."""
        return {
            "inbox_queued": sum(i.queued() for i in self._inboxes),
            "inbox_dropped": sum(i.overflow_total() for i in self._inboxes),
        }

    def tokens(self, key: str, timeout: float) -> list[str]:
        """The key expressions of the liveliness tokens alive now under ``key``."""
        replies = self.session.liveliness().get(key, timeout=timeout)
        return sorted(str(r.ok.key_expr) for r in replies if r.ok is not None)

    def declare_alive(self, name: str) -> None:
        """Declare this process's liveliness token ``vservo/<robot>/alive/<name>``."""
        self.declare_token(self.keys.alive(name))

    def watch_alive(self, on_change: Callable[[str, bool], None]) -> Any:
        """Call ``on_change(name, alive)`` for every token present now and every later change;
        returns the liveliness subscriber (undeclared with the bus, or earlier by the caller)."""

        def changed(sample: zenoh.Sample) -> None:
            on_change(Keys.service_of(str(sample.key_expr)), sample.kind == zenoh.SampleKind.PUT)

        sub = self.session.liveliness().declare_subscriber(
            self.keys.alive_all, zenoh.handlers.Callback(changed, indirect=False), history=True
        )
        self._declared.append(sub)
        return sub

    def wait_alive(
        self,
        names: Iterable[str],
        timeout: float,
        stop: Callable[[], bool] = lambda: False,
    ) -> set[str]:
        """Wait until all ``names`` have liveliness tokens, at most ``timeout`` seconds or until
        ``stop()``; return those still missing.

        A service declares its token after its subscriptions; both go to the router in
        order, so once the token is seen here, a message published from here reaches it.
        """
        missing = set(names)
        cond = threading.Condition()

        def changed(name: str, alive: bool) -> None:
            with cond:
                if alive:
                    missing.discard(name)
                cond.notify_all()

        sub = self.watch_alive(changed)
        deadline = time.monotonic() + timeout
        try:
            with cond:
                while missing and not stop():
                    remaining = deadline - time.monotonic()
                    if remaining <= 0:
                        break
                    cond.wait(min(remaining, 0.1))
                return set(missing)
        finally:
            self.undeclare(sub)

    def queryable(self, key: str, answer: Callable[[], bytes]) -> None:
        """Answer every query on ``key`` with ``answer()``, run on Zenoh's thread: it must be
        quick (return prepared bytes)."""

        def handle(query: zenoh.Query) -> None:
            try:
                payload = answer()
            except Exception as exc:  # report to the querier instead of killing the thread
                query.reply_err(f"{type(exc).__name__}: {exc}".encode())
                return
            query.reply(key, payload)

        self._declared.append(
            self.session.declare_queryable(key, zenoh.handlers.Callback(handle, indirect=False))
        )

    def query_all(self, key: str, timeout: float) -> list[bytes]:
        """Every successful reply to a query on ``key`` within ``timeout`` seconds."""
        out = []
        # No consolidation: repliers on the same key (one supervisor per host) all count.
        replies = self.session.get(key, timeout=timeout, consolidation=zenoh.ConsolidationMode.NONE)
        for reply in replies:
            if reply.ok is not None:
                out.append(reply.ok.payload.to_bytes())
        return out

    def query(self, key: str, timeout: float) -> bytes | None:
        """The first successful reply to a query on ``key``, or None if none came in time."""
        for reply in self.session.get(key, timeout=timeout):
            if reply.ok is not None:
                return reply.ok.payload.to_bytes()
            if reply.err is not None:
                log.warning(
                    "query %s answered with an error: %r", key, reply.err.payload.to_bytes()
                )
        return None
