"""An experiment's jobs in local worker processes that end with their parent."""

from __future__ import annotations

import concurrent.futures
import ctypes
import multiprocessing
import signal
import sys
from collections.abc import Callable, Iterable, Iterator

__all__ = ["map_in_processes", "terminate_with_parent"]


def terminate_with_parent() -> None:
    """Ask Linux to send this process SIGTERM when its parent dies: a training run then stops at its next safe point
    (checkpointed) instead of running on, orphaned, after its driver was killed."""
    if sys.platform.startswith("linux"):
        PR_SET_PDEATHSIG = 1
        ctypes.CDLL(None, use_errno=True).prctl(PR_SET_PDEATHSIG, signal.SIGTERM)


def map_in_processes(function: Callable, jobs: Iterable, parallel: int) -> Iterator:
    """``function(job)`` for each job, ``parallel`` at a time in spawned processes (``import torchrl`` sets spawn,
    so ``function`` must be importable in a child), yielding the results in the jobs' order."""
    spawn = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(parallel, mp_context=spawn, initializer=terminate_with_parent) as pool:
        yield from pool.map(function, jobs)
