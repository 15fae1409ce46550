"""A coarse decision grid over the house, so the planning baselines run there as on the gridworld.

ADT-greedy, coverage and random reason about cells and shortest paths between them. On the
house's 300 x 300 costmap that is 60,000 targets and paths hundreds of cells long, and, more to
the point, the robot sees a 2 m disc, not a cell, so per-cell bookkeeping at 0.1 m means little.
As Ahmadi & Stone's regions do, the baselines therefore act on a coarse grid of square blocks
(``stride_m`` on a side, 1 m by default):

* a block is a *node* when the costmap cell at its centre is a reachable goal;
* two nodes are joined when they are 8-neighbours with a straight, collision-free line between
  their centres on the inflated costmap, at the robot's cruise speed;
* a block is *seen* when its centre cell is seen; a detected event counts in the block holding
  its source.

``CoarseAgent`` translates: the inner agent sees a world with the coarse ``grid_shape``,
``free_cells`` and ``path_table``, coarse infos, and its coarse goal becomes the centre cell of
the block (the house then plans and drives there at full resolution). The learned DPS-max agent
needs none of this: it acts on the full costmap.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import numpy as np
from scipy.sparse import csr_matrix

from csweep_mj.core.grid_map import GridPathTable, ShortestPaths, check_path_graph_size
from csweep_mj.core.world import Agent
from csweep_mj.sim.house_env import HouseWorld
from csweep_mj.sim.planner import line_of_sight

_NEIGHBOURS_8 = ((-1, -1), (-1, 0), (-1, 1), (0, -1), (0, 1), (1, -1), (1, 0), (1, 1))


class CoarseWorld:
    """The coarse view of a house world at its current cubicle pose (see the module docstring).

    Args:
        world: the house world (after ``reset``).
        stride_m: block size in metres.
    """

    def __init__(self, world: HouseWorld, stride_m: float = 1.0) -> None:
        self._world = world
        self.n_robots: int = getattr(world, "n_robots", 1)
        """The robots of the house (a team's agents decide for each, ``agents.team``)."""
        res = world.costmap.resolution_m
        self.stride_cells = max(1, round(stride_m / res))
        height, width = world.grid_shape
        self._fine_width = width
        k = self.stride_cells
        self.grid_shape = (-(-height // k), -(-width // k))
        n_blocks = self.grid_shape[0] * self.grid_shape[1]
        rows, cols = np.divmod(np.arange(n_blocks), self.grid_shape[1])
        centre_rows = np.minimum(rows * k + k // 2, height - 1)
        centre_cols = np.minimum(cols * k + k // 2, width - 1)
        self._centre = centre_rows * width + centre_cols
        """(n_blocks,) fine flat index of each block's centre cell."""
        reachable = np.flatnonzero(world.goal_mask())
        is_node = np.isin(self._centre, reachable)
        self.free_cells = np.flatnonzero(is_node)
        check_path_graph_size(self.free_cells.size)  # before the graph's edges are checked
        self._block_of_centre = np.full(height * width, -1, dtype=np.int64)
        self._block_of_centre[self._centre] = np.arange(self._centre.size)
        inflated = world.inflated_costmap()
        speed = world.cruise_speed_mps
        src, dst, secs = [], [], []
        node_set = set(self.free_cells.tolist())
        for block in self.free_cells.tolist():
            r, c = divmod(block, self.grid_shape[1])
            a = (int(centre_rows[block]), int(centre_cols[block]))
            for dr, dc in _NEIGHBOURS_8:
                r2, c2 = r + dr, c + dc
                other = r2 * self.grid_shape[1] + c2
                inside = 0 <= r2 < self.grid_shape[0] and 0 <= c2 < self.grid_shape[1]
                if inside and other in node_set:
                    b = (int(centre_rows[other]), int(centre_cols[other]))
                    if line_of_sight(inflated, a, b):
                        src.append(block)
                        dst.append(other)
                        secs.append(res * float(np.hypot(a[0] - b[0], a[1] - b[1])) / speed)
        dense = {b: i for i, b in enumerate(self.free_cells.tolist())}
        graph = csr_matrix(
            (secs, ([dense[b] for b in src], [dense[b] for b in dst])),
            shape=(self.free_cells.size, self.free_cells.size),
        )
        self._paths = ShortestPaths(graph, self.free_cells, wait_s=1.0)

    def path_table(self, src_block: int) -> GridPathTable:
        """Shortest coarse paths from ``src_block`` to every node."""
        return self._paths.table(src_block)

    def fine_cell(self, block: int) -> int:
        """The costmap cell at the centre of ``block`` (the goal the house drives to)."""
        return int(self._centre[block])

    def block_of(self, fine_cell: int) -> int:
        """The block holding a costmap cell."""
        row, col = divmod(int(fine_cell), self._fine_width)
        return (row // self.stride_cells) * self.grid_shape[1] + col // self.stride_cells

    def nearest_node(self, fine_cell: int) -> int:
        """The node whose centre is nearest a costmap cell (the robot's block, off the grid)."""
        block = self.block_of(fine_cell)
        if self._paths_has(block):
            return block
        row, col = divmod(int(fine_cell), self._fine_width)
        centres = self._centre[self.free_cells]
        d2 = (centres // self._fine_width - row) ** 2 + (centres % self._fine_width - col) ** 2
        return int(self.free_cells[int(np.argmin(d2))])

    def _paths_has(self, block: int) -> bool:
        i = np.searchsorted(self.free_cells, block)
        return bool(i < self.free_cells.size and self.free_cells[i] == block)

    def translate_info(self, info: dict[str, Any]) -> dict[str, Any]:
        """A house info dict in coarse cells (the keys agents read)."""
        seen_blocks = self._block_of_centre[info["seen_cells"]]
        keep = seen_blocks >= 0
        detected = np.array([self.block_of(c) for c in info["detected_cells"].tolist()], np.int64)
        mask = np.zeros(self.grid_shape[0] * self.grid_shape[1], dtype=bool)
        mask[self.free_cells] = True
        coarse = {
            **info,
            "action_mask": mask,
            "robot_cell": self.nearest_node(info["robot_cell"]),
            "seen_cells": seen_blocks[keep],
            "seen_times_s": info["seen_times_s"][keep],
            "detected_cells": detected,
        }
        if "robot_cells" in info:  # a team: where each robot stands and drives, in blocks
            coarse["robot_cells"] = np.array(
                [self.nearest_node(c) for c in info["robot_cells"].tolist()], np.int64
            )
            coarse["robot_goals"] = np.array(
                [self.block_of(g) if g >= 0 else -1 for g in info["robot_goals"].tolist()],
                np.int64,
            )
        return coarse


class CoarseAgent:
    """Runs a grid agent on the house's coarse decision grid.

    Args:
        world: the house world.
        make_inner: builds the inner agent for a ``CoarseWorld``.
        name: the agent's name.
        stride_m: block size in metres.
    """

    def __init__(
        self,
        world: HouseWorld,
        make_inner: Callable[[CoarseWorld], Agent],
        name: str,
        stride_m: float = 1.0,
    ) -> None:
        self.name = name
        self._world = world
        self._make_inner = make_inner
        self._stride_m = stride_m
        self._cubicle_version = -1
        self.coarse: CoarseWorld | None = None
        self.inner: Agent | None = None

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Rebuilds the coarse grid when the costmap changed (keeping what the agent learned
        otherwise), then resets the inner agent."""
        if self._world.costmap_version != self._cubicle_version or self.inner is None:
            self.coarse = CoarseWorld(self._world, self._stride_m)
            self.inner = self._make_inner(self.coarse)
            self._cubicle_version = self._world.costmap_version
        assert self.coarse is not None
        self.inner.reset(obs, self.coarse.translate_info(info))

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The centre cell of the block the inner agent chooses."""
        assert self.coarse is not None and self.inner is not None
        return self.coarse.fine_cell(self.inner.act(obs, self.coarse.translate_info(info)))

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Passes the outcome on in coarse cells."""
        assert self.coarse is not None and self.inner is not None
        coarse_action = self.coarse.block_of(action)
        self.inner.observe(coarse_action, reward, obs, self.coarse.translate_info(info))
