"""Team strategies for ``core.team_gridworld.TeamGridWorld`` (beyond the paper).

One agent object decides for every robot of the team: each ``act`` answers for the robot whose
decision is due (``info["robot"]``), and each ``observe`` takes what the whole team saw.

* ``TeamAdtGreedyAgent`` (``adt-greedy``/``adt-greedy-total`` with ``--robots N``): ADT-greedy
  with one shared model of the rates, learned from every robot's sightings; a robot never picks
  a cell another robot stands on or is heading to.
* ``TeamCoverageAgent`` (``coverage``): the boustrophedon patrol cut into N parts of equal
  length (cells), one part per robot, each patrolled as the single robot patrols the whole.
* ``PartitionAdtGreedyAgent`` (``adt-partition``), after Ahmadi and Stone's multi-robot system
  (ICRA 2006), as near as its published outline allows: the area is split into one region per
  robot and the split is renegotiated as workloads change. Regions start as the robots'
  path-distance Voronoi cells (every free cell to the robot nearest by path at the start).
  Every ``rebalance_every_s`` the workload of a region is the sum of the shared model's rates
  over its cells; while two neighbouring regions differ, the heavier one hands the lighter one
  its border cell farthest from its own robot, as long as that narrows the gap. Each robot runs
  ADT-greedy with targets in its own region only (its paths may cross others').
"""

from __future__ import annotations

from typing import Any

import numpy as np

from csweep_mj.agents.adt_greedy import AdtGreedyAgent, AdtGreedyConfig
from csweep_mj.agents.coverage import boustrophedon_order
from csweep_mj.core.gridworld import neighbour_table


class TeamAdtGreedyAgent(AdtGreedyAgent):
    """ADT-greedy for a team (module docstring): the shared model, and the other robots' cells
    and goals left out of each robot's choice."""

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The best free cell that no other robot stands on or drives to."""
        self.now_s = float(info["time_s"])
        scores = self.team_scores(info)
        return int(self._world.free_cells[np.argmax(scores)])

    def team_scores(self, info: dict[str, Any]) -> np.ndarray:
        """(n_free,) the deciding robot's ``scores``, ``-inf`` at the cells another robot
        stands on or drives to."""
        robot = int(info["robot"])
        scores = self.scores(int(info["robot_cells"][robot]))
        taken = np.concatenate([np.delete(info["robot_cells"], robot),
                                np.delete(info["robot_goals"], robot)])
        scores[np.isin(self._world.free_cells, taken)] = -np.inf
        return scores


class TeamAdtGreedyTotalAgent(TeamAdtGreedyAgent):
    """The literal reading of ADT-greedy for a team: expected events of the trip, not per
    second."""

    name = "adt-greedy-total"
    per_second = False


class TeamCoverageAgent:
    """The coverage patrol split into one part of equal length per robot (module docstring).

    Args:
        world: a team world (``n_robots``).
        seed: unused; kept for a uniform constructor.
    """

    name = "coverage"

    def __init__(self, world: Any, seed: int = 0) -> None:
        del seed
        order = boustrophedon_order(world.grid_shape, world.free_cells)
        self._parts = np.array_split(order, world.n_robots)
        height, width = world.grid_shape
        self._covered = np.zeros((world.n_robots, height * width), dtype=bool)
        self._next = [0] * world.n_robots

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Every robot starts its part from its first cell."""
        self._covered[:] = False
        self._next = [0] * len(self._parts)

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The next cell of the deciding robot's part not covered in its lap yet."""
        robot = int(info["robot"])
        part, covered = self._parts[robot], self._covered[robot]
        while self._next[robot] < part.size and covered[part[self._next[robot]]]:
            self._next[robot] += 1
        if self._next[robot] == part.size:  # a lap of the part is done: the next one
            covered[:] = False
            covered[info["robot_cells"][robot]] = True
            self._next[robot] = 0
            if part.size == 1:
                return int(part[0])
            return self.act(obs, info)
        return int(part[self._next[robot]])

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Marks the cells the team passed over as covered in every robot's lap (a cell another
        robot just saw need not be visited again in this lap)."""
        self._covered[:, info["seen_cells"]] = True


class PartitionAdtGreedyAgent(TeamAdtGreedyAgent):
    """ADT-greedy in regions renegotiated by workload (module docstring).

    Args:
        world: a team world.
        seed: unused (the rule is deterministic).
        config: ADT-greedy's constants (fresh defaults when None).
        rebalance_every_s: simulated seconds between renegotiations (200 s: a few trips of a
            20 x 20 map, long enough for the rates behind a region's workload to move).
        max_trades: cells handed over at most per renegotiation (a region moves by its border,
            a few cells at a time, as a negotiation between neighbours would).
    """

    name = "adt-partition"

    def __init__(
        self,
        world: Any,
        seed: int = 0,
        config: AdtGreedyConfig | None = None,
        rebalance_every_s: float = 200.0,
        max_trades: int = 20,
    ) -> None:
        super().__init__(world, seed, config)
        self.rebalance_every_s = rebalance_every_s
        self.max_trades = max_trades
        blocked = np.ones(world.grid_shape[0] * world.grid_shape[1], dtype=bool)
        blocked[world.free_cells] = False  # the free cells' graph (the gridworld's, the house's
        self._neighbours = neighbour_table(blocked.reshape(world.grid_shape))  # coarse grid)
        self.region = np.full(world.grid_shape[0] * world.grid_shape[1], -1, dtype=np.int64)
        """(H*W,) the robot owning each free cell (-1: a wall)."""
        self._next_rebalance_s = 0.0

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Regions start as the robots' path-distance Voronoi cells."""
        super().reset(obs, info)
        distances = np.stack(
            [self._world.path_table(int(c)).duration_s for c in info["robot_cells"]]
        )
        self.region[:] = -1
        self.region[self._world.free_cells] = np.argmin(distances, axis=0)
        self._next_rebalance_s = self.rebalance_every_s

    def workloads(self) -> np.ndarray:
        """(N,) each region's summed rates (the shared model's)."""
        free = self._world.free_cells
        return np.bincount(
            self.region[free], weights=self.rate_per_s[free], minlength=self._world.n_robots
        )

    def rebalance(self, robot_cells: np.ndarray) -> int:
        """One renegotiation (module docstring); returns the cells handed over."""
        trades = 0
        while trades < self.max_trades:
            load = self.workloads()
            best = None
            for cell in self._world.free_cells:  # the most unequal pair of neighbours
                mine = self.region[cell]
                for other in self._neighbours[cell]:
                    theirs = self.region[other] if other >= 0 else -1
                    if theirs >= 0 and theirs != mine and load[mine] > load[theirs]:
                        gap = load[mine] - load[theirs]
                        if best is None or gap > best[0]:
                            best = (gap, int(mine), int(theirs))
            if best is None:
                break
            gap, heavy, light = best
            border = [
                int(c) for c in self._world.free_cells
                if self.region[c] == heavy and light in self.region[self._neighbours[c][
                    self._neighbours[c] >= 0]]
            ]
            far = self._world.path_table(int(robot_cells[heavy])).duration_s
            index = {int(c): j for j, c in enumerate(self._world.free_cells)}
            cell = max(border, key=lambda c: (far[index[c]], c))
            rate = self.rate_per_s[cell]
            if abs(gap - 2 * rate) >= gap or int(robot_cells[heavy]) == cell:
                break  # handing it over would not narrow the gap
            self.region[cell] = light
            trades += 1
        return trades

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """ADT-greedy's best target in the robot's own region (renegotiating first when due)."""
        self.now_s = float(info["time_s"])
        if self.now_s >= self._next_rebalance_s:
            self.rebalance(info["robot_cells"])
            self._next_rebalance_s = self.now_s + self.rebalance_every_s
        robot = int(info["robot"])
        scores = self.team_scores(info)
        scores[self.region[self._world.free_cells] != robot] = -np.inf
        if np.isneginf(scores).all():  # a region emptied by trades: anywhere free will do
            return int(info["robot_cells"][robot])
        return int(self._world.free_cells[np.argmax(scores)])


TEAM_AGENTS = {
    TeamAdtGreedyAgent.name: TeamAdtGreedyAgent,
    TeamAdtGreedyTotalAgent.name: TeamAdtGreedyTotalAgent,
    TeamCoverageAgent.name: TeamCoverageAgent,
    PartitionAdtGreedyAgent.name: PartitionAdtGreedyAgent,
}
"""The agents that decide for a team, by the names ``make_agent`` takes."""
