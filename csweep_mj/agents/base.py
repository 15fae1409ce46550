"""The small interface every agent shares, in the gridworld and in the house.

An agent is built for one world (it may read the world's grid shape, free cells and planned
paths, see ``csweep_mj.core.world``), then driven by the evaluation loop::

    obs, info = world.reset(seed=s)
    agent.reset(obs, info)
    while ...:
        action = agent.act(obs, info)
        obs, reward, terminated, truncated, info = world.step(action)
        agent.observe(action, reward, obs, info)
"""

from __future__ import annotations

from typing import Any, Protocol, runtime_checkable

import numpy as np


@runtime_checkable
class Agent(Protocol):
    """Chooses goal cells."""

    name: str

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Forgets the previous run (not what was learned) and notes the start state."""
        ...

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The flat index of the next goal cell (a cell where ``info["action_mask"]`` is True)."""
        ...

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Learns from the outcome of ``action``."""
        ...
