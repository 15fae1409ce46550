"""Team strategies for ``core.team_gridworld.TeamGridWorld`` (beyond the paper).

One agent object decides for every robot of the team: each ``act`` answers for the robot whose
decision is due (``info["robot"]``), and each ``observe`` takes what the whole team saw.

* ``TeamAdtGreedyAgent`` (``adt-greedy``/``adt-greedy-total`` with ``--robots N``): ADT-greedy
  with one shared model of the rates, learned from every robot's sightings; a robot never picks
  a cell another robot stands on or is heading to.
* ``TeamCoverageAgent`` (``coverage``): the boustrophedon patrol cut into N parts of equal
  length (cells), one part per robot, each patrolled as the single robot patrols the whole.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from csweep_mj.agents.adt_greedy import AdtGreedyAgent
from csweep_mj.agents.coverage import boustrophedon_order


class TeamAdtGreedyAgent(AdtGreedyAgent):
    """ADT-greedy for a team (module docstring): the shared model, and the other robots' cells
    and goals left out of each robot's choice."""

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The best free cell that no other robot stands on or drives to."""
        self.now_s = float(info["time_s"])
        robot = int(info["robot"])
        scores = self.scores(int(info["robot_cells"][robot]))
        taken = np.concatenate([np.delete(info["robot_cells"], robot),
                                np.delete(info["robot_goals"], robot)])
        scores[np.isin(self._world.free_cells, taken)] = -np.inf
        return int(self._world.free_cells[np.argmax(scores)])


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


TEAM_AGENTS = {
    TeamAdtGreedyAgent.name: TeamAdtGreedyAgent,
    TeamAdtGreedyTotalAgent.name: TeamAdtGreedyTotalAgent,
    TeamCoverageAgent.name: TeamCoverageAgent,
}
"""The agents that decide for a team, by the names ``make_agent`` takes."""
