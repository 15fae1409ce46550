"""Benchmarks behind `csweep bench`: each module here exposes ``rows(quick) -> list[BenchRow]``.

Every row measures something against a reference measured in the same process, and reports the
median of repeated timings, so the ratio means something on whatever machine runs it.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass


@dataclass(frozen=True)
class BenchRow:
    """One benchmark figure.

    Attributes:
        name: what was measured, e.g. ``"grid.decisions_per_s.random"``.
        value: the measured median.
        unit: the unit of ``value``.
        reference: the reference measured in the same run (same unit), or None.
        reference_name: what the reference is.
        target: the figure the issue asks for, or None; ``meets_target`` compares against it.
        higher_is_better: direction of ``value`` against ``target``.
    """

    name: str
    value: float
    unit: str
    reference: float | None = None
    reference_name: str = ""
    target: float | None = None
    higher_is_better: bool = True

    @property
    def ratio(self) -> float | None:
        """value / reference (for rates: speed-up; for times: slow-down)."""
        if self.reference is None or self.reference == 0:
            return None
        return self.value / self.reference

    @property
    def meets_target(self) -> bool | None:
        """Whether ``value`` meets ``target``; None when there is no target."""
        if self.target is None:
            return None
        return self.value >= self.target if self.higher_is_better else self.value <= self.target

    def as_dict(self) -> dict:
        """The row with its derived ratio and target verdict, for JSON output."""
        out = asdict(self)
        out["ratio"] = self.ratio
        out["meets_target"] = self.meets_target
        return out


def median_seconds(fn: Callable[[], object], repeats: int, warmup: int = 1) -> float:
    """Median wall-clock seconds of ``fn()`` over ``repeats`` calls after ``warmup`` calls."""
    for _ in range(warmup):
        fn()
    samples = []
    for _ in range(repeats):
        start = time.perf_counter()
        fn()
        samples.append(time.perf_counter() - start)
    return statistics.median(samples)
