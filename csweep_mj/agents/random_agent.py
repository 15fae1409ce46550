"""The random agent: a uniformly random free goal cell at every decision."""

from __future__ import annotations

from typing import Any

import numpy as np

from csweep_mj.core.world import SweepWorld


class RandomAgent:
    """Picks a goal uniformly among the free cells.

    Args:
        world: the world it acts in.
        seed: seed of its own random generator.
    """

    name = "random"

    def __init__(self, world: SweepWorld, seed: int) -> None:
        self._free = world.free_cells
        self._rng = np.random.default_rng([seed, 0xA6E7])

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Nothing to forget."""

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """A uniformly random free cell."""
        return int(self._free[self._rng.integers(self._free.size)])

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Learns nothing."""
