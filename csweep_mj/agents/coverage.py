"""Coverage patrol: a boustrophedon cycle over every free cell (the paper's Figure 1b)."""

from __future__ import annotations

from typing import Any

import numpy as np

from csweep_mj.core.world import SweepWorld


def boustrophedon_order(grid_shape: tuple[int, int], free_cells: np.ndarray) -> np.ndarray:
    """Free cells in lawn-mower order: row 0 left to right, row 1 right to left, and so on.

    Args:
        grid_shape: (H, W).
        free_cells: (n,) flat indices of free cells.

    Returns:
        (n,) the same cells, reordered.
    """
    width = grid_shape[1]
    rows, cols = np.divmod(np.asarray(free_cells), width)
    snake_cols = np.where(rows % 2 == 0, cols, width - 1 - cols)
    return np.asarray(free_cells)[np.lexsort((snake_cols, rows))]


class CoverageAgent:
    """Patrols every free cell in a fixed boustrophedon cycle, ignoring events.

    Each lap visits the cells in ``boustrophedon_order``; a cell already passed over during the
    current lap (on the way to another) is skipped, so a lap covers every cell once with as
    little travel as the order allows. When every cell is covered the next lap starts.

    Args:
        world: the world it acts in.
        seed: unused (the patrol is deterministic); kept for a uniform constructor.
    """

    name = "coverage"

    def __init__(self, world: SweepWorld, seed: int = 0) -> None:
        del seed
        self._order = boustrophedon_order(world.grid_shape, world.free_cells)
        height, width = world.grid_shape
        self._covered = np.zeros(height * width, dtype=bool)
        self._next = 0

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Starts a lap from the first cell of the order."""
        self._covered[:] = False
        self._covered[info["seen_cells"]] = True
        self._next = 0

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The next cell of the lap not covered yet."""
        if self._order.size == 1:
            return int(self._order[0])
        while self._next < self._order.size and self._covered[self._order[self._next]]:
            self._next += 1
        if self._next == self._order.size:
            self._covered[:] = False
            self._covered[info["robot_cell"]] = True
            self._next = 0
            return self.act(obs, info)
        return int(self._order[self._next])

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Marks the cells passed over as covered."""
        self._covered[info["seen_cells"]] = True
