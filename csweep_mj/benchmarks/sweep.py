"""Sweep benchmarks: what each executor adds to a task (scheduling, result files) against the
task's own run, in the same process; and the start of a local Ray."""

from __future__ import annotations

import statistics
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from csweep_mj.benchmarks import BenchRow
from csweep_mj.experiments.sweep import Sweep, SweepTask, run_sweep, run_task

TASK = SweepTask(
    events="periodic",
    bound=1,
    reward="telescoping",
    instances=(0,),
    max_steps=200,
    eval_interval_steps=100,
    eval_duration_s=200.0,
    patience=10,
    train_seed=0,
    seeds=(0,),
    steps_s=300,
)
"""A task of a few seconds: training, evaluations, comparison and result file, all of it."""


def _fresh_s(run: Callable[[str], object]) -> float:
    """Seconds of ``run(directory)`` in a new empty sweep directory (a task with a result would
    be skipped)."""
    with tempfile.TemporaryDirectory() as directory:
        start = time.perf_counter()
        run(str(Path(directory) / "sweep"))
        return time.perf_counter() - start


def _median_fresh(run: Callable[[str], object], repeats: int) -> float:
    """Median of ``_fresh_s(run)`` over ``repeats`` runs after one untimed run (imports, the
    compiled kernels and the map's path tables are loaded once per process)."""
    _fresh_s(run)
    return statistics.median(_fresh_s(run) for _ in range(repeats))


def _overhead_row(executor: str, executor_s: float, direct_s: float) -> BenchRow:
    """What ``executor`` adds to a task: its time through the executor less the task's own."""
    return BenchRow(
        name=f"sweep.task_overhead_s.{executor}",
        value=executor_s - direct_s,
        unit="s per task",
        reference=direct_s,
        reference_name="the task itself (run_task in this process)",
        higher_is_better=False,
    )


def rows(quick: bool) -> list[BenchRow]:
    """The sweep rows of ``csweep bench``."""
    repeats = 1 if quick else 3
    direct_s = _median_fresh(lambda d: run_task(TASK, d), repeats)
    local_s = _median_fresh(lambda d: run_sweep(Sweep(d, (TASK,)), "local", workers=1), repeats)
    out = [_overhead_row("local", local_s, direct_s)]
    try:
        import ray
    except ImportError:
        return out  # the ray rows need the optional extra

    def on_ray(directory: str) -> None:
        run_sweep(Sweep(directory, (TASK,)), "ray")

    start = time.perf_counter()
    ray.init(num_cpus=1, include_dashboard=False, log_to_driver=False)
    try:
        _fresh_s(on_ray)  # a cold worker: it imports torch and the project first
        start_s = time.perf_counter() - start
        ray_s = statistics.median(_fresh_s(on_ray) for _ in range(repeats))
    finally:
        ray.shutdown()
    start_s -= ray_s  # the start and the cold worker, less what the task itself took
    out += [
        _overhead_row("ray", ray_s, direct_s),
        BenchRow(
            name="sweep.ray_start_s",
            value=start_s,
            unit="s per sweep",
            reference=direct_s,
            reference_name="one task (a local Ray's start and its first worker's imports)",
            higher_is_better=False,
        ),
    ]
    return out
