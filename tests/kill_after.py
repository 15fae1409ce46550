"""A training progress sink that stops a run the way a kill would (for resume tests)."""

from csweep_mj.agents.progress import ProgressStats


class KillAfter:
    """Raises ``KeyboardInterrupt`` at the ``n``-th evaluation report."""

    def __init__(self, n: int) -> None:
        self.n = n

    def report(self, stats: ProgressStats) -> None:
        if stats.evaluated:
            self.n -= 1
            if self.n == 0:
                raise KeyboardInterrupt
