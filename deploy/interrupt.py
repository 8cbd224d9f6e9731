"""Ctrl-C and progress for the long commands (``run``, ``up``, ``replay``, ``view``, every
``bench``).

A terminal's Ctrl-C sends SIGINT to the whole foreground process group. The first SIGINT or
SIGTERM raises ``KeyboardInterrupt`` in the main thread; the command's ``finally`` blocks
then stop what it started (each stack's supervisor stops its services, SIGKILL after 10 s).
Later signals are ignored, so that a second Ctrl-C cannot cut that cleanup short and leave
processes behind. ``deploy.cli.main`` prints one line and exits 130 — no traceback.
"""

from __future__ import annotations

import contextlib
import os
import signal
import sys
import time
from collections.abc import Callable, Iterator
from types import FrameType, TracebackType
from typing import Any, NoReturn, TextIO

from tqdm import tqdm

EXIT_INTERRUPTED = 130  # 128 + SIGINT, what shells report for a command stopped by Ctrl-C


def _interrupt(_signum: int, _frame: FrameType | None) -> None:
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    signal.signal(signal.SIGTERM, signal.SIG_IGN)
    raise KeyboardInterrupt


def exit_interrupted() -> NoReturn:
    """End an interrupted command now, with ``EXIT_INTERRUPTED``, once its clean-up has
    run. Not through the interpreter's shutdown: an interrupted ``bench features`` once
    ended there by SIGINT (status −2) after it had printed its line, with SIGINT ignored by
    then — a native library re-armed it (LLVM, inside llvmlite, installs SIGINT handlers of
    its own). Everything the command wrote is closed by then; the standard streams are
    flushed here."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(EXIT_INTERRUPTED)


def install() -> None:
    """SIGINT and SIGTERM raise ``KeyboardInterrupt`` once, in the main thread."""
    signal.signal(signal.SIGINT, _interrupt)
    signal.signal(signal.SIGTERM, _interrupt)


@contextlib.contextmanager
def exit_quietly_on_interrupt() -> Iterator[None]:
    """For a helper process of a command (a campaign's trial): ``install``, and exit
    ``EXIT_INTERRUPTED`` without a traceback once the body has cleaned up."""
    install()
    try:
        yield
    except KeyboardInterrupt:
        exit_interrupted()


@contextlib.contextmanager
def keep_on_interrupt(path: str | None, results: Callable[[], dict[str, Any]]) -> Iterator[None]:
    """A bench's ``--json PATH`` written with what it has measured so far (``results()``,
    plus ``"interrupted": true``) when Ctrl-C comes; the interrupt then goes on."""
    try:
        yield
    except KeyboardInterrupt:
        if path:
            from vservo.deploy.output import write_json

            write_json(path, {**results(), "interrupted": True})
        raise


class Progress:
    """Work done out of ``total`` (``unit``: singular, e.g. ``run``), its rate and the time
    left (tqdm's estimate).

    On a terminal: tqdm's live bar on stderr. Elsewhere (logs, CI): one line on ``out`` at
    every tenth of the work, with the same numbers, so that a log is not flooded."""

    def __init__(self, total: int, unit: str, out: TextIO | None = None) -> None:
        self.total = total
        self.unit = unit
        self.done = 0
        self._out = out or sys.stdout
        self._started = time.monotonic()
        self._bar: tqdm[None] | None = None
        if sys.stderr.isatty():
            self._bar = tqdm(total=total, unit=unit, dynamic_ncols=True)

    def __enter__(self) -> Progress:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self._bar is not None:
            self._bar.close()

    def advance(self, n: int = 1) -> None:
        self.done += n
        if self._bar is not None:
            self._bar.update(n)
            return
        step = max(1, self.total // 10)
        if self.done == self.total or self.done % step == 0:
            meter = tqdm.format_meter(
                self.done,
                self.total,
                time.monotonic() - self._started,
                unit=self.unit,
                bar_format="{n_fmt}/{total_fmt} {unit}s done, {rate_fmt}, {remaining} left",
            )
            print(f"  {meter}", file=self._out, flush=True)
