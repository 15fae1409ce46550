"""The gridworld team as a PettingZoo AEC environment (the optional ``pettingzoo`` extra).

``TeamSweepAEC`` wraps ``TeamGridWorld``: the agents are ``robot_0 .. robot_{N-1}``, and the
agent selected is the robot whose decision is due (each acts when its option ends, so the turn
order follows the drives, not a fixed cycle). ``observe(agent)`` is the world's observation
from that robot's seat (its cell in the robot channel). The team shares one reward: each step's
telescoping reward goes to every robot, so each agent's return is the team's. Episodes are
continual: ``max_time_s`` truncates every agent at that simulated time. ``infos[agent]`` holds
``action_mask`` (``int8``, Gymnasium's and PettingZoo's convention) and the world's step info
for the agent selected.
"""

from __future__ import annotations

import functools
from typing import Any

import gymnasium as gym
import numpy as np

try:
    from pettingzoo import AECEnv
except ImportError as err:  # an optional extra
    raise ImportError("the team AEC environment needs pettingzoo: pip install "
                      "'csweep_mj[pettingzoo]'") from err

from csweep_mj.core.gridworld import GridWorldSpec
from csweep_mj.core.team_gridworld import TeamGridWorld


class TeamSweepAEC(AECEnv):
    """N robots sweep one gridworld, one agent per robot (see the module docstring).

    Args:
        spec: the world's recipe, ``robots`` at least 2.
        max_time_s: simulated seconds of an episode.
        render_mode: None (no rendering).
    """

    metadata = {"name": "csweep_team_v0", "render_modes": [], "is_parallelizable": False}  # noqa: RUF012

    def __init__(
        self, spec: GridWorldSpec, max_time_s: float = 2000.0, render_mode: str | None = None
    ) -> None:
        super().__init__()
        world = spec.make()
        if not isinstance(world, TeamGridWorld):
            raise ValueError("a team environment needs robots >= 2")
        self.world = world
        self.max_time_s = max_time_s
        self.render_mode = render_mode
        self.possible_agents = [f"robot_{k}" for k in range(world.n_robots)]

    @functools.cache  # noqa: B019 (PettingZoo's pattern: one space per agent)
    def observation_space(self, agent: str) -> gym.spaces.Space:
        """Every robot sees the same kind of grid."""
        return self.world.observation_space

    @functools.cache  # noqa: B019
    def action_space(self, agent: str) -> gym.spaces.Space:
        """A goal cell."""
        return self.world.action_space

    def reset(self, seed: int | None = None, options: dict[str, Any] | None = None) -> None:
        """Starts an episode; the first robot to decide is robot 0."""
        options = {"time_limit_s": self.max_time_s, **(options or {})}
        _, info = self.world.reset(seed=seed, options=options)
        self.agents = list(self.possible_agents)
        self.rewards = dict.fromkeys(self.agents, 0.0)
        self._cumulative_rewards = dict.fromkeys(self.agents, 0.0)
        self.terminations = dict.fromkeys(self.agents, False)
        self.truncations = dict.fromkeys(self.agents, False)
        self._set_infos(info)
        self.agent_selection = self.possible_agents[info["robot"]]

    def observe(self, agent: str) -> np.ndarray:
        """The grid from ``agent``'s seat."""
        return self.world.observation_of(self.possible_agents.index(agent))

    def step(self, action: Any) -> None:
        """The selected robot's goal; then the next robot whose decision is due is selected."""
        agent = self.agent_selection
        if self.terminations[agent] or self.truncations[agent]:
            self._was_dead_step(action)
            return
        _, reward, _, truncated, info = self.world.step(int(action))
        self._cumulative_rewards[agent] = 0.0
        self.rewards = dict.fromkeys(self.agents, float(reward))
        if truncated:
            self.truncations = dict.fromkeys(self.agents, True)
        self._set_infos(info)
        self.agent_selection = self.possible_agents[info["robot"]]
        self._accumulate_rewards()

    def _set_infos(self, info: dict[str, Any]) -> None:
        mask = np.asarray(info["action_mask"], dtype=np.int8)
        self.infos = {a: {"action_mask": mask} for a in self.agents}
        self.infos[self.possible_agents[info["robot"]]].update(
            {k: v for k, v in info.items() if k != "action_mask"}
        )

    def render(self) -> None:
        """No rendering."""

    def close(self) -> None:
        """Nothing to free."""
