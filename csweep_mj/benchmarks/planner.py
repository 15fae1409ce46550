"""A* speed on a house-like 300x300 costmap, against references measured in the same run.

References: ``scipy.sparse.csgraph.dijkstra`` one-to-all on the same 8-connected graph (the issue
asks A* to be no slower), and a pure-Python heapq A* (a reference only: it shows what compiling the
search buys). All three must agree on the shortest cost, or the benchmark fails.
"""

from __future__ import annotations

import heapq
import math
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.sparse.csgraph import dijkstra

from csweep_mj.benchmarks import BenchRow, median_seconds
from csweep_mj.sim.planner import astar, octile_graph, smooth_path

ASTAR_TARGET_MS = 10.0
"""The issue's target for A* between far corners of the 300x300 map."""


class PlannerBenchError(RuntimeError):
    """The planners disagree on the shortest cost (a correctness failure, not a slow run)."""


@dataclass(frozen=True)
class HouseMapSpec:
    """The synthetic house-like costmap the benchmark plans on."""

    size_cells: int = 300
    """Side of the square grid (0.1 m cells: a 30 m house)."""
    room_cells: int = 60
    """Side of one room of the regular room lattice."""
    wall_cells: int = 2
    """Wall thickness."""
    door_cells: int = 10
    """Width of the one doorway in each wall between neighbouring rooms."""
    n_boxes: int = 60
    """Furniture boxes dropped at random."""
    box_max_cells: int = 14
    """Largest side of a furniture box."""
    inflation_cells: int = 2
    """Obstacle inflation radius (robot radius over resolution)."""
    seed: int = 7
    """Seed for the doorway positions and the boxes."""


def house_like_grid(spec: HouseMapSpec) -> np.ndarray:
    """A seeded house-like inflated costmap: room walls with doorways, random boxes.

    Args:
        spec: map parameters.

    Returns:
        (size, size) bool, True = blocked; the cells next to the two far corners are free.
    """
    rng = np.random.default_rng(spec.seed)
    n = spec.size_cells
    walls = np.zeros((n, n), dtype=np.uint8)
    walls[: spec.wall_cells, :] = walls[-spec.wall_cells :, :] = 1
    walls[:, : spec.wall_cells] = walls[:, -spec.wall_cells :] = 1
    lines = range(spec.room_cells, n - spec.wall_cells, spec.room_cells)
    for line in lines:
        walls[line : line + spec.wall_cells, :] = 1
        walls[:, line : line + spec.wall_cells] = 1
    room_starts = range(0, n, spec.room_cells)
    for line in lines:
        for room in room_starts:
            span = spec.room_cells - spec.door_cells - 2 * spec.wall_cells
            door = room + spec.wall_cells + int(rng.integers(0, span))
            walls[line : line + spec.wall_cells, door : door + spec.door_cells] = 0
            door = room + spec.wall_cells + int(rng.integers(0, span))
            walls[door : door + spec.door_cells, line : line + spec.wall_cells] = 0
    for _ in range(spec.n_boxes):
        height, width = rng.integers(3, spec.box_max_cells + 1, size=2)
        row, col = rng.integers(0, n - spec.box_max_cells, size=2)
        walls[row : row + height, col : col + width] = 1
    side = 2 * spec.inflation_cells + 1
    disc = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (side, side))
    blocked = cv2.dilate(walls, disc).astype(bool)
    margin = spec.wall_cells + spec.inflation_cells
    corner = margin + spec.box_max_cells
    blocked[margin:corner, margin:corner] = False
    blocked[n - corner : n - margin, n - corner : n - margin] = False
    return blocked


def far_corners(spec: HouseMapSpec) -> tuple[tuple[int, int], tuple[int, int]]:
    """The start and goal cells next to opposite corners of ``house_like_grid(spec)``."""
    margin = spec.wall_cells + spec.inflation_cells
    far = spec.size_cells - 1 - margin
    return (margin, margin), (far, far)


def python_astar_cost(blocked: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> float:
    """Shortest cost by a plain heapq A* in pure Python (same graph; a speed reference only).

    Args:
        blocked: (H, W) bool, True = blocked.
        start: (row, col) start cell (free).
        goal: (row, col) goal cell (free).

    Returns:
        The shortest path cost in cells, ``inf`` when unreachable.
    """
    height, width = blocked.shape
    free = (~blocked).ravel().tolist()
    diagonal_cost = math.sqrt(2.0)
    goal_row, goal_col = goal

    def heuristic(row: int, col: int) -> float:
        d_row, d_col = abs(goal_row - row), abs(goal_col - col)
        return max(d_row, d_col) + (diagonal_cost - 1.0) * min(d_row, d_col)

    best = {start: 0.0}
    open_set = [(heuristic(*start), 0.0, start)]
    while open_set:
        _, g, (row, col) = heapq.heappop(open_set)
        if (row, col) == goal:
            return g
        if g > best[(row, col)]:
            continue
        for d_row in (-1, 0, 1):
            for d_col in (-1, 0, 1):
                nr, nc = row + d_row, col + d_col
                if (d_row == 0 and d_col == 0) or not (0 <= nr < height and 0 <= nc < width):
                    continue
                if not free[nr * width + nc]:
                    continue
                if d_row and d_col:
                    if not (free[row * width + nc] and free[nr * width + col]):
                        continue
                    step = diagonal_cost
                else:
                    step = 1.0
                cost = g + step
                if cost < best.get((nr, nc), math.inf):
                    best[(nr, nc)] = cost
                    heapq.heappush(open_set, (cost + heuristic(nr, nc), cost, (nr, nc)))
    return math.inf


def rows(quick: bool) -> list[BenchRow]:
    """A* between far corners of the house-like map, against Dijkstra and pure-Python A*.

    Args:
        quick: fewer repeats (for a smoke run).

    Returns:
        Rows: A* time against scipy Dijkstra (target 10 ms), A* / Dijkstra time (target 1),
        A* time against pure-Python A*, and path smoothing time against A*.

    Raises:
        PlannerBenchError: the three searches disagree on the shortest cost.
    """
    spec = HouseMapSpec()
    blocked = house_like_grid(spec)
    start, goal = far_corners(spec)
    width = blocked.shape[1]
    graph = octile_graph(blocked)
    start_flat, goal_flat = start[0] * width + start[1], goal[0] * width + goal[1]

    path = astar(blocked, start, goal)
    dijkstra_cost = float(dijkstra(graph, indices=start_flat)[goal_flat])
    python_cost = python_astar_cost(blocked, start, goal)
    for name, cost in (("scipy dijkstra", dijkstra_cost), ("pure-Python A*", python_cost)):
        if not math.isclose(path.cost, cost, rel_tol=1e-12):
            raise PlannerBenchError(f"A* cost {path.cost!r} differs from {name}'s {cost!r}")

    repeats = 5 if quick else 31
    astar_s = median_seconds(lambda: astar(blocked, start, goal), repeats)
    dijkstra_s = median_seconds(lambda: dijkstra(graph, indices=start_flat), repeats)
    python_s = median_seconds(
        lambda: python_astar_cost(blocked, start, goal), 1 if quick else 5, warmup=0
    )
    smooth_s = median_seconds(lambda: smooth_path(blocked, path.cells), repeats)
    astar_ms = 1e3 * astar_s
    return [
        BenchRow(
            name="planner.astar_far_corners_ms",
            value=astar_ms,
            unit="ms",
            reference=1e3 * dijkstra_s,
            reference_name="scipy.sparse.csgraph.dijkstra one-to-all, same graph",
            target=ASTAR_TARGET_MS,
            higher_is_better=False,
        ),
        BenchRow(
            name="planner.astar_over_dijkstra",
            value=astar_s / dijkstra_s,
            unit="x",
            target=1.0,
            higher_is_better=False,
        ),
        BenchRow(
            name="planner.astar_far_corners_ms.vs_python",
            value=astar_ms,
            unit="ms",
            reference=1e3 * python_s,
            reference_name="pure-Python heapq A* (reference only)",
            higher_is_better=False,
        ),
        BenchRow(
            name="planner.smooth_path_ms",
            value=1e3 * smooth_s,
            unit="ms",
            reference=astar_ms,
            reference_name="the A* search that made the path",
            higher_is_better=False,
        ),
    ]
