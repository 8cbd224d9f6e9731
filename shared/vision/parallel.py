"""Disjoint shares of one computation on a few threads: the vision kernels release the GIL
(numba ``nogil``), so that shares of their rows or points run at once, and every share
writes its own slice of the output, so the result does not depend on the thread count."""

from __future__ import annotations

import concurrent.futures
import functools
import itertools
from collections.abc import Callable

import numpy as np


def split(n: int, threads: int) -> list[tuple[int, int]]:
    """``threads`` contiguous shares [a, b) of range(n) (fewer when n is small)."""
    edges = np.linspace(0, n, min(threads, max(n, 1)) + 1).round().astype(int)
    return [(int(a), int(b)) for a, b in itertools.pairwise(edges) if b > a]


def run(jobs: list[Callable[[], None]]) -> None:
    """Run ``jobs`` (nogil kernels writing disjoint outputs): the first on the calling thread,
    which is already running, the others on the pool meanwhile."""
    futures = [_pool().submit(job) for job in jobs[1:]]
    try:
        if jobs:
            jobs[0]()
    finally:
        for future in futures:
            future.result()


def in_shares(sizes: list[int], threads: int, work: Callable[[int, int, int], None]) -> None:
    """``work(i, lo, hi)`` over range(sizes[i]) for every i, in one parallel section of
    ``threads`` jobs: job t takes the t-th contiguous share of every item (one wake-up of the
    threads for all of them, each thread a fair part of each)."""
    shares = [split(n, threads) for n in sizes]

    def job(t: int) -> None:
        for i, share in enumerate(shares):
            if t < len(share):
                work(i, *share[t])

    run([functools.partial(job, t) for t in range(max(map(len, shares), default=0))])


@functools.cache
def _pool() -> concurrent.futures.ThreadPoolExecutor:
    return concurrent.futures.ThreadPoolExecutor(max_workers=8, thread_name_prefix="vision")
