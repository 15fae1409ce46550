"""ADT-greedy, after Ahmadi & Stone (2005): learn per-cell event rates, go where most is expected.

Two readings of the paper's rule (section III: "the target cell that leads to the path with the
highest expected number of events"): ``adt-greedy`` (the default) divides the expected events by
the trip's duration, as the one public reimplementation (SPUR) does, and the paper's coverage
figure fits it better (see ``eval/README.md``); ``adt-greedy-total`` takes the words literally
and maximises the expected events of the trip, however long.

The rule, with the constants of ``AdtGreedyConfig``:

Learning (the binomial assumption: cell ``g`` produces an event each second with probability
``p_g``; the unbounded assumption: events accumulate). For each cell the agent keeps a discounted
count of events found ``n_g`` and of seconds the cell went unseen ``T_g``. When the robot sees
cell ``g`` at time ``t`` after ``u = t - last_seen_g`` unseen seconds and finds ``k`` events there::

    w   = exp(-u / forgetting_time_s)        # evidence fades with time
    n_g = w * n_g + k
    T_g = w * T_g + u
    p_g = (n_g + prior_rate_per_s * prior_weight_s) / (T_g + prior_weight_s)

A cell never seen keeps ``p_g = prior_rate_per_s``. Without events, ``n_g`` fades to 0 and every
``p_g`` falls towards the same small value: the agent "unlearns" towards uniform sweeping, which
is how the original tracks a changing distribution.

Planning. For every free target ``j`` with planned path ``c_1 .. c_L`` entered at ``a_1 .. a_L``
seconds after departure, the expected number of events collected is, under both assumptions,
``E_j = sum_k p_{c_k} * (t_now + a_k - last_seen_{c_k})``; the agent goes to
``argmax_j E_j / duration_j`` (expected detections per second of the trip; ``adt-greedy-total``:
``argmax_j E_j``), the first such target in free-cell order on ties. Choosing its own cell (wait)
is one of the targets.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np

from csweep_mj.core.world import SweepWorld


@dataclass(frozen=True)
class AdtGreedyConfig:
    """Constants of ADT-greedy. The paper names none of them: these are the project's, each
    chosen once for every world and event kind, with the reason.

    Attributes:
        prior_rate_per_s: event rate assumed for a cell before any evidence (uniform prior).
            0.01 per second is the order of one source's rate spread over its neighbourhood
            (the paper's locations fire at 0.01-0.1 per second); it makes unseen cells worth a
            visit without outweighing a cell that has shown events.
        prior_weight_s: how many unseen seconds the prior is worth against evidence. 100 s is
            a few trips: after that long unseen, a cell's own record dominates its estimate.
        forgetting_time_s: time constant over which old evidence fades. 2,000 s spans many
            visits to every cell of a 20 x 20 map (so a steady rate is learned well) and is
            short against a 20,000 s run (so a moved source is relearned within it), the
            original's "unlearning" towards uniform sweeping.
    """

    prior_rate_per_s: float = 0.01
    prior_weight_s: float = 100.0
    forgetting_time_s: float = 2000.0


class TripPlanner:
    """An agent that goes to the free cell whose trip scores best: ADT-greedy's planning step,
    shared by the agents that score trips their own way (``scores``)."""

    _world: SweepWorld
    now_s: float

    def scores(self, robot_cell: int) -> np.ndarray:
        """(n_free,) the score of the trip from ``robot_cell`` to each free cell."""
        raise NotImplementedError

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The free cell with the highest score (the first in free-cell order on ties)."""
        self.now_s = float(info["time_s"])
        return int(self._world.free_cells[np.argmax(self.scores(int(info["robot_cell"])))])


class AdtGreedyAgent(TripPlanner):
    """ADT-greedy (see the module docstring for the exact rule).

    Args:
        world: the world it acts in (for its free cells and planned paths).
        seed: unused (the rule is deterministic); kept for a uniform constructor.
        config: the constants (fresh defaults when None).
    """

    name = "adt-greedy"
    per_second = True
    """Divide a trip's expected events by its duration (False: the literal rule)."""

    def __init__(self, world: SweepWorld, seed: int = 0, config: AdtGreedyConfig | None = None):
        del seed
        self.config = config if config is not None else AdtGreedyConfig()
        self._world = world
        height, width = world.grid_shape
        n_cells = height * width
        self.found_events = np.zeros(n_cells)
        self.unseen_s = np.zeros(n_cells)
        self.last_seen_s = np.zeros(n_cells)
        self.now_s = 0.0

    @property
    def rate_per_s(self) -> np.ndarray:
        """(H*W,) the current estimate ``p_g`` of every cell."""
        cfg = self.config
        return (self.found_events + cfg.prior_rate_per_s * cfg.prior_weight_s) / (
            self.unseen_s + cfg.prior_weight_s
        )

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """A new run starts at time 0 with nothing pending: every cell counts as just seen."""
        self.last_seen_s[:] = 0.0
        self.now_s = 0.0

    def scores(self, robot_cell: int) -> np.ndarray:
        """(n_free,) expected events per second of the trip to each free cell (the trip's
        expected events when not ``per_second``)."""
        table = self._world.path_table(robot_cell)
        cells = table.cells
        valid = cells >= 0
        rate = self.rate_per_s[cells]
        unseen = self.now_s + table.arrival_s - self.last_seen_s[cells]
        expected = np.where(valid, rate * unseen, 0.0).sum(axis=1)
        return expected / table.duration_s if self.per_second else expected

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Updates the counts of every cell seen during the step."""
        seen = info["seen_cells"]
        if seen.size:
            times = info["seen_times_s"]
            found = np.zeros(self.found_events.size)
            np.add.at(found, info["detected_cells"], 1.0)
            unseen = times - self.last_seen_s[seen]
            fade = np.exp(-unseen / self.config.forgetting_time_s)
            self.found_events[seen] = fade * self.found_events[seen] + found[seen]
            self.unseen_s[seen] = fade * self.unseen_s[seen] + unseen
            self.last_seen_s[seen] = times
        self.now_s = float(info["time_s"])


class AdtGreedyTotalAgent(AdtGreedyAgent):
    """ADT-greedy read literally: the trip with the most expected events, not per second."""

    name = "adt-greedy-total"
    per_second = False
