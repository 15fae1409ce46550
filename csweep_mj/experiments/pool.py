"""Independent runs on worker processes, their results in the order they were given."""

from __future__ import annotations

import concurrent.futures
import multiprocessing
from collections.abc import Callable, Sequence
from typing import Any, TypeVar

Item = TypeVar("Item")


def _worker_init() -> None:
    """A worker's torch runs on one thread (the workers share the CPUs)."""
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
    spawned (no state is inherited from this process) with torch on one thread each.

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
        max_workers=workers, mp_context=context, initializer=_worker_init
    ) as pool:
        futures = {pool.submit(run, item): k for k, item in enumerate(items)}
        for done, future in enumerate(concurrent.futures.as_completed(futures), start=1):
            ordered[futures[future]] = future.result()
            if on_result is not None:
                on_result(futures[future], ordered[futures[future]])
            if progress is not None:
                progress(done, len(items))
    return ordered
