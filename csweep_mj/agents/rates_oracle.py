"""The rates oracle: ADT-greedy's planner with the true sources in place of learned rates.

A reference for how far a planner of this kind can go, beside ``dps_upper_bound`` (the sum of
the rates, which no travelling robot reaches). It reads the instance's event locations, which no
agent may know: every source's cell, its per-second probability (binomial) or its period
(periodic), and the per-cell bound. It knows nothing about pending events beyond what it has
seen: it remembers when it last saw each cell, and expects there what a source of that kind
leaves in that many unseen seconds. For periodic events it does **not** use the phase: with the
phase and the last sighting, every pending event would be known exactly, which is knowledge of
pending events the robot has not seen. The phase counts as uniform.

Expected pending events at a source cell unseen for ``u`` whole seconds (events occur within a
second before the robot looks, so a cell just seen holds none), with bound ``B`` (None: none):

* binomial, probability ``p``: ``E[min(K, B)]`` with ``K ~ Binomial(u, p)``, i.e.
  ``sum_{j<B} P(K > j)`` (the bound blocks events, so the pending count is the capped count);
* periodic, period ``T``, phase uniform: ``K`` is ``q = u // T`` or ``q + 1`` with probability
  ``(u mod T) / T``, so ``E[min(K, B)] = (1 - r/T) min(q, B) + (r/T) min(q + 1, B)``.

Planning, ADT-greedy's per-second rule with these expectations: for every free target ``j`` whose
shortest path enters cells ``c_1 .. c_L`` at ``a_1 .. a_L`` seconds after departure, the trip
collects ``E_j = sum_k E[pending at c_k after t_now + a_k - last_seen_{c_k} seconds]``, and the
agent goes to ``argmax_j E_j / duration_j`` (the first such target in free-cell order on ties).
"""

from __future__ import annotations

from typing import Any

import numpy as np
from scipy.stats import binom

from csweep_mj.agents.adt_greedy import TripPlanner
from csweep_mj.core.events import EventKind


class RatesOracleAgent(TripPlanner):
    """ADT-greedy's planner with the true sources (an oracle; see the module docstring).

    Args:
        world: a gridworld with binomial or periodic events (it reads ``world.locations`` and
            ``world.event_spec``).
        seed: unused (the rule is deterministic); kept for a uniform constructor.

    Raises:
        ValueError: the world has no binomial or periodic event locations.
    """

    name = "rates-oracle"

    def __init__(self, world: Any, seed: int = 0) -> None:
        del seed
        spec = getattr(world, "event_spec", None)
        if spec is None or spec.kind not in (EventKind.BINOMIAL, EventKind.PERIODIC):
            raise ValueError("agent rates-oracle needs binomial or periodic events")
        if spec.lifetime_s is not None:
            raise ValueError("agent rates-oracle assumes events that never vanish (no lifetime)")
        self._world = world
        self._kind = spec.kind
        self._bound = spec.bound
        self._sources = world.locations
        height, width = world.grid_shape
        self.last_seen_s = np.zeros(height * width)
        self.now_s = 0.0

    def expected_pending(self, source: int, unseen_s: np.ndarray) -> np.ndarray:
        """Expected pending events at source ``source`` (its index in ``world.locations``)
        after each of ``unseen_s`` seconds unseen (whole seconds; less than 1 gives 0)."""
        loc = self._sources[source]
        u = np.maximum(np.floor(unseen_s), 0.0)
        bound = self._bound
        if self._kind is EventKind.BINOMIAL:
            if bound is None:
                return u * loc.probability
            return sum(binom.sf(j, u, loc.probability) for j in range(bound))
        q, r = np.divmod(u, loc.period_s)
        cap = np.inf if bound is None else bound
        late = r / loc.period_s
        return (1.0 - late) * np.minimum(q, cap) + late * np.minimum(q + 1.0, cap)

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """A new run starts at time 0 with nothing pending: every cell counts as just seen."""
        self.last_seen_s[:] = 0.0
        self.now_s = 0.0

    def scores(self, robot_cell: int) -> np.ndarray:
        """(n_free,) expected events per second of the trip to each free cell."""
        table = self._world.path_table(robot_cell)
        expected = np.zeros(table.cells.shape[0])
        for k, loc in enumerate(self._sources):
            on_path = table.cells == loc.cell  # (n, L): where each path enters the source
            rows, steps = np.nonzero(on_path)
            unseen = self.now_s + table.arrival_s[rows, steps] - self.last_seen_s[loc.cell]
            np.add.at(expected, rows, self.expected_pending(k, unseen))
        return expected / table.duration_s

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Notes when each cell seen during the step was seen."""
        seen = info["seen_cells"]
        if seen.size:
            self.last_seen_s[seen] = info["seen_times_s"]
        self.now_s = float(info["time_s"])
