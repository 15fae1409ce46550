"""Progress reports of a training run: what a trainer reports, and a console that shows it."""

from __future__ import annotations

import math
import sys
import time
from dataclasses import dataclass
from typing import Protocol, TextIO

from tqdm import tqdm


@dataclass(frozen=True)
class ProgressStats:
    """A progress report.

    Attributes:
        steps: training steps done (per instance).
        steps_per_s: training steps per second since the previous report, summed over the
            instances training.
        training: instances still training.
        last_dps: DPS of each training instance's last evaluation (NaN before the first).
        rho: each training instance's rho.
        evaluated: whether this report follows an evaluation.
    """

    steps: int
    steps_per_s: float
    training: int
    last_dps: tuple[float, ...]
    rho: tuple[float, ...]
    evaluated: bool


class Progress(Protocol):
    """Receives progress reports from a trainer (whoever made it closes it)."""

    def report(self, stats: ProgressStats) -> None:
        """Shows one report."""
        ...


def _mean(values: tuple[float, ...]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan


def format_stats(stats: ProgressStats) -> str:
    """One line: steps, steps/s, last evaluation DPS and rho (means over a group)."""
    group = f" (mean of {stats.training})" if stats.training > 1 else ""
    return (
        f"step {stats.steps:,} | {stats.steps_per_s:,.0f} steps/s | "
        f"DPS {_mean(stats.last_dps):.4f} | rho {_mean(stats.rho):.4f}{group}"
    )


class ConsoleProgress:
    """A tqdm bar on a terminal; plain lines otherwise (one per evaluation, one per minute).

    Args:
        stream: where to write (default: standard error).
        total_steps: the step cap, for the bar.
        line_interval_s: least seconds between plain lines that follow no evaluation.
        prefix: put before every plain line (e.g. a sweep task's name); with one, plain lines
            are written on a terminal too (several tasks would garble one bar).
    """

    def __init__(
        self,
        stream: TextIO | None = None,
        total_steps: int | None = None,
        line_interval_s: float = 60.0,
        prefix: str = "",
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.line_interval_s = line_interval_s
        self.prefix = prefix
        self._last_line = -math.inf
        is_tty = hasattr(self.stream, "isatty") and self.stream.isatty() and not prefix
        self._bar = tqdm(total=total_steps, file=self.stream, unit="step") if is_tty else None

    def report(self, stats: ProgressStats) -> None:
        """Moves the bar, or writes a line when due."""
        if self._bar is not None:
            self._bar.update(stats.steps - self._bar.n)
            self._bar.set_postfix_str(
                f"DPS {_mean(stats.last_dps):.4f} rho {_mean(stats.rho):.4f}", refresh=False
            )
            return
        now = time.monotonic()
        if stats.evaluated or now - self._last_line >= self.line_interval_s:
            self._last_line = now
            print(self.prefix + format_stats(stats), file=self.stream, flush=True)

    def close(self) -> None:
        """Closes the bar."""
        if self._bar is not None:
            self._bar.close()
