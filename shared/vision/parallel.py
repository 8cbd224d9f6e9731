"""Disjoint parts of one computation on a few threads: the vision kernels release the GIL
(numba ``nogil``), so that parts of their rows or points run at once, and every part writes
its own slice of the output, so the result does not depend on the thread count.

The threads share the parts as they come free (self-scheduling, as OpenMP's ``dynamic``
schedule does), not as fixed halves: the calling thread starts at once, a pool thread some
time later (it has to wake, and in a virtual machine its vCPU may have to be scheduled
first), and with fixed halves the caller then waited for the late half's whole length.
Now the one who starts late takes fewer parts."""

from __future__ import annotations

import concurrent.futures
import functools
import itertools
import threading
from collections.abc import Callable, Sequence

import numpy as np

PARTS_PER_THREAD = 4  # of the largest item; smaller items get proportionally fewer


def split(n: int, threads: int) -> list[tuple[int, int]]:
    """``threads`` contiguous shares [a, b) of range(n) (fewer when n is small)."""
    edges = np.linspace(0, n, min(threads, max(n, 1)) + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in itertools.pairwise(edges) if b > a]


def run(jobs: Sequence[Callable[[], None]], threads: int) -> None:
    """Run ``jobs`` (nogil kernels writing disjoint outputs) on ``threads`` threads, the
    calling thread one of them: each takes the next job not yet taken until none is left.
    Jobs start in list order, so put the longest first."""
    lock = threading.Lock()
    pending = iter(jobs)

    def take() -> None:
        while True:
            with lock:
                job = next(pending, None)
            if job is None:
                return
            job()

    helpers = [_pool().submit(take) for _ in range(min(threads, len(jobs)) - 1)]
    try:
        take()
    finally:
        for helper in helpers:
            helper.result()


def in_shares(sizes: list[int], threads: int, work: Callable[[int, int, int], None]) -> None:
    """``work(i, lo, hi)`` over range(sizes[i]) for every i, in one parallel section of
    ``threads`` threads (one wake-up of the pool for all items). Each item is cut into
    contiguous parts, ``PARTS_PER_THREAD`` per thread for the largest and proportionally
    fewer for smaller ones (one part each on one thread), largest items first."""
    if threads <= 1:
        for i, n in enumerate(sizes):
            if n > 0:
                work(i, 0, n)
        return
    largest = max(sizes, default=0)
    jobs = [
        functools.partial(work, i, lo, hi)
        for i, n in sorted(enumerate(sizes), key=lambda item: -item[1])
        if n > 0
        for lo, hi in split(n, max(1, round(threads * PARTS_PER_THREAD * n / largest)))
    ]
    run(jobs, threads)


@functools.cache
def _pool() -> concurrent.futures.ThreadPoolExecutor:
    return concurrent.futures.ThreadPoolExecutor(max_workers=8, thread_name_prefix="vision")
