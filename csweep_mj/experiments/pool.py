"""Independent runs on worker processes, their results in the order they were given."""

from __future__ import annotations

import concurrent.futures
import ctypes
import multiprocessing
import os
import signal
import sys
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

Item = TypeVar("Item")
_PR_SET_PDEATHSIG = 1
"""``prctl``'s option that sends the caller a signal when its parent dies (linux/prctl.h)."""


def _worker_init(parent_pid: int) -> None:
    """A worker dies with the process that started it (Linux's parent-death signal: a killed
    sweep leaves no worker training on), and its torch runs on one thread (the workers share
    the CPUs)."""
    if sys.platform.startswith("linux"):
        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(_PR_SET_PDEATHSIG, signal.SIGKILL)
        if os.getppid() != parent_pid:  # the parent died before the signal was set
            os._exit(1)
    import torch

    torch.set_num_threads(1)


def map_in_workers(
    run: Callable[[Item], Any],
    items: Sequence[Item],
    workers: int,
    progress: Callable[[int, int], None] | None = None,
    on_result: Callable[[int, Any], None] | None = None,
) -> list[Any]:
    """``[run(item) for item in items]`` on ``workers`` processes (1: in this process).

    The results do not depend on ``workers``: each run is seeded by its item alone. Workers are
    spawned (no state is inherited from this process) with torch on one thread each, and die
    with this process (on Linux) however it ends.

    Args:
        run: a module-level function (it is pickled to the workers).
        items: its arguments, one run each.
        workers: worker processes.
        progress: called with (runs done, runs in all) as runs finish.
        on_result: called with (the item's index, its result) as each run finishes.
    """
    if workers <= 1:
        results = []
        for k, item in enumerate(items):
            results.append(run(item))
            if on_result is not None:
                on_result(k, results[-1])
            if progress is not None:
                progress(k + 1, len(items))
        return results
    ordered: list[Any] = [None] * len(items)
    context = multiprocessing.get_context("spawn")
    with concurrent.futures.ProcessPoolExecutor(
        max_workers=workers,
        mp_context=context,
        initializer=_worker_init,
        initargs=(os.getpid(),),
    ) as pool:
        futures = {pool.submit(run, item): k for k, item in enumerate(items)}
        for done, future in enumerate(concurrent.futures.as_completed(futures), start=1):
            ordered[futures[future]] = future.result()
            if on_result is not None:
                on_result(futures[future], ordered[futures[future]])
            if progress is not None:
                progress(done, len(items))
    return ordered
