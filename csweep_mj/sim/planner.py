"""Grid path planning on the inflated costmap: exact A*, line-of-sight smoothing, metres.

The graph: one node per free cell of an ``(H, W)`` bool grid (True = blocked); the 8 neighbours are
joined, orthogonal moves cost 1 cell and diagonal moves sqrt(2) cells. **Corner rule:** a diagonal
move is allowed only when both orthogonal cells it passes between are free, so no path clips the
corner of a blocked cell. The search itself is compiled (``_astar.c``: binary-heap open set,
octile heuristic, integer move counts so costs are exact; see there), with a pure Python twin
(``astar_reference``) that gives the same paths where the extension is not built.

Coordinates: cells are ``(row, col)``; on the costmap row 0 is the minimum y and col 0 the minimum
x, and a cell's centre is ``x = ox + (col + 0.5) * res``, ``y = oy + (row + 0.5) * res``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
import scipy.sparse

from csweep_mj.extensions import compiled
from csweep_mj.sim import astar_reference

_astar = compiled("csweep_mj.sim._astar") or astar_reference
"""The compiled search (``_astar.c``), or its pure Python twin where it is not built."""

_MOVES = ((-1, 0), (1, 0), (0, -1), (0, 1), (-1, -1), (-1, 1), (1, -1), (1, 1))
"""The 8 moves as (d_row, d_col): 4 orthogonal, then 4 diagonal."""


class PlannerError(ValueError):
    """Bad input to the planner (wrong grid type, cell outside the grid, bad resolution)."""


class NoPathError(PlannerError):
    """No path exists: the start or goal cell is blocked, or the goal is unreachable."""


@dataclass(frozen=True)
class GridPath:
    """A shortest 8-connected path on a grid.

    Attributes:
        cells: (n, 2) int64 ``(row, col)`` cells from start to goal, read-only.
        n_straight: orthogonal moves on the path.
        n_diagonal: diagonal moves on the path.
        expanded_cells: cells the search expanded to find it.
    """

    cells: np.ndarray
    n_straight: int
    n_diagonal: int
    expanded_cells: int

    @property
    def cost(self) -> float:
        """Path length in cells: ``n_straight + n_diagonal * sqrt(2)``."""
        return self.n_straight + self.n_diagonal * math.sqrt(2.0)


def _check_grid(blocked: np.ndarray) -> np.ndarray:
    """``blocked`` as a C-contiguous (H, W) bool array, or PlannerError."""
    if not isinstance(blocked, np.ndarray) or blocked.ndim != 2 or blocked.dtype != np.bool_:
        raise PlannerError("blocked must be a 2-D numpy bool array (True = blocked)")
    if blocked.size == 0:
        raise PlannerError("blocked grid is empty")
    return np.ascontiguousarray(blocked)


def _check_cell(shape: tuple[int, int], cell: tuple[int, int], what: str) -> tuple[int, int]:
    """``cell`` as a (row, col) pair of ints inside ``shape``, or PlannerError."""
    if len(cell) != 2:
        raise PlannerError(f"{what} must be a (row, col) pair, got {cell!r}")
    row, col = int(cell[0]), int(cell[1])
    if not (0 <= row < shape[0] and 0 <= col < shape[1]):
        raise PlannerError(f"{what} cell ({row}, {col}) is outside the {shape[0]}x{shape[1]} grid")
    return row, col


def astar(blocked: np.ndarray, start: tuple[int, int], goal: tuple[int, int]) -> GridPath:
    """Shortest 8-connected path from ``start`` to ``goal`` (exact octile cost, corner rule).

    Ties between equally short paths are broken deterministically (same grid, same path).

    Args:
        blocked: (H, W) bool, True where the (inflated) costmap is blocked.
        start: (row, col) start cell.
        goal: (row, col) goal cell.

    Returns:
        The path, start and goal included (a single cell when ``start == goal``).

    Raises:
        PlannerError: ``blocked`` is not a 2-D bool array, or a cell is outside it.
        NoPathError: ``start`` or ``goal`` is blocked, or ``goal`` is unreachable.
    """
    grid = _check_grid(blocked)
    height, width = grid.shape
    start_rc = _check_cell(grid.shape, start, "start")
    goal_rc = _check_cell(grid.shape, goal, "goal")
    for what, cell in (("start", start_rc), ("goal", goal_rc)):
        if grid[cell]:
            raise NoPathError(f"no path: {what} cell {cell} is blocked")
    n_straight, n_diagonal, path_bytes, expanded = _astar.search(
        grid.view(np.uint8),
        height,
        width,
        start_rc[0] * width + start_rc[1],
        goal_rc[0] * width + goal_rc[1],
    )
    if path_bytes is None:
        raise NoPathError(
            f"no path: goal cell {goal_rc} is unreachable from start cell {start_rc} "
            f"({expanded} cells reachable)"
        )
    flat = np.frombuffer(path_bytes, dtype=np.int64)
    cells = np.stack(np.divmod(flat, width), axis=1)
    cells.setflags(write=False)
    return GridPath(cells, n_straight, n_diagonal, expanded)


def octile_graph(blocked: np.ndarray) -> scipy.sparse.csr_matrix:
    """The graph ``astar`` searches, as a sparse matrix for ``scipy.sparse.csgraph``.

    Args:
        blocked: (H, W) bool, True = blocked.

    Returns:
        (H*W, H*W) float64 CSR matrix; entry ``[u, v]`` is the move cost (1 or sqrt(2)) from flat
        cell ``u`` to flat cell ``v``; blocked cells have no edges.
    """
    grid = _check_grid(blocked)
    height, width = grid.shape
    free = ~grid
    # Pad with blocked cells so every move's target (and corner cells) can be read by slicing.
    padded = np.pad(free, 1, constant_values=False)
    flat = np.arange(height * width, dtype=np.int64).reshape(height, width)

    def shifted(d_row: int, d_col: int) -> np.ndarray:
        """(H, W) bool: the cell at (row + d_row, col + d_col) is free."""
        return padded[1 + d_row : 1 + d_row + height, 1 + d_col : 1 + d_col + width]

    sources, targets, weights = [], [], []
    for d_row, d_col in _MOVES:
        ok = free & shifted(d_row, d_col)
        if d_row and d_col:
            ok &= shifted(d_row, 0) & shifted(0, d_col)
        src = flat[ok]
        sources.append(src)
        targets.append(src + d_row * width + d_col)
        weights.append(np.full(src.size, math.sqrt(2.0) if d_row and d_col else 1.0))
    n_cells = height * width
    return scipy.sparse.csr_matrix(
        (np.concatenate(weights), (np.concatenate(sources), np.concatenate(targets))),
        shape=(n_cells, n_cells),
    )


def line_of_sight(blocked: np.ndarray, start: tuple[int, int], end: tuple[int, int]) -> bool:
    """Whether the segment between two cell centres touches no blocked cell.

    A cell counts as touched when its closed square meets the segment, so a segment through a
    cell corner must have all four cells around that corner free (the supercover of the segment;
    this matches the corner rule). Exact integer arithmetic, compiled.

    Args:
        blocked: (H, W) bool, True = blocked.
        start: (row, col) of the first cell.
        end: (row, col) of the second cell.

    Returns:
        True when no blocked cell touches the segment.

    Raises:
        PlannerError: bad grid, or a cell outside it.
    """
    grid = _check_grid(blocked)
    r0, c0 = _check_cell(grid.shape, start, "start")
    r1, c1 = _check_cell(grid.shape, end, "end")
    return _astar.line_of_sight(grid.view(np.uint8), *grid.shape, r0, c0, r1, c1)


def smooth_path(blocked: np.ndarray, cells: np.ndarray) -> np.ndarray:
    """Shortcut a grid path to waypoints joined by collision-free straight segments.

    From each waypoint, the next one is the furthest path cell found visible by a galloping then
    bisecting search along the path; only segments proven clear by ``line_of_sight`` are kept, so
    the result is collision-free on ``blocked`` and, by the triangle inequality, no longer than
    the input path.

    Args:
        blocked: (H, W) bool, True = blocked (the grid the path was planned on).
        cells: (n, 2) int ``(row, col)`` path whose consecutive cells are 8-neighbours obeying the
            corner rule (as ``astar`` returns).

    Returns:
        (m, 2) int64 waypoints, a subsequence of ``cells`` with the same first and last cell.

    Raises:
        PlannerError: ``cells`` is not a non-empty (n, 2) array of cells inside the grid.
    """
    grid = _check_grid(blocked)
    path = np.asarray(cells, dtype=np.int64)
    if path.ndim != 2 or path.shape[1] != 2 or len(path) == 0:
        raise PlannerError("cells must be a non-empty (n, 2) array of (row, col)")
    if (path < 0).any() or (path >= np.array(grid.shape)).any():
        raise PlannerError("cells must lie inside the grid")

    grid_bytes = grid.view(np.uint8)
    rows, cols = path[:, 0].tolist(), path[:, 1].tolist()

    def visible(i: int, j: int) -> bool:
        return _astar.line_of_sight(grid_bytes, *grid.shape, rows[i], cols[i], rows[j], cols[j])

    last = len(path) - 1
    keep = [0]
    anchor = 0
    while anchor < last:
        good = anchor + 1  # a grid step obeying the corner rule is always visible
        step = 1
        bad = None
        while bad is None and good < last:
            probe = min(anchor + 2 * step, last)
            if visible(anchor, probe):
                good, step = probe, 2 * step
            else:
                bad = probe
        while bad is not None and bad - good > 1:
            middle = (good + bad) // 2
            if visible(anchor, middle):
                good = middle
            else:
                bad = middle
        keep.append(good)
        anchor = good
    return path[keep]


def cells_to_xy_m(
    cells: np.ndarray, origin_xy_m: tuple[float, float], resolution_m: float
) -> np.ndarray:
    """Cell centres in metres.

    Args:
        cells: (n, 2) int ``(row, col)``.
        origin_xy_m: (x, y) of the costmap's minimum corner, metres.
        resolution_m: cell side, metres.

    Returns:
        (n, 2) float64 ``(x, y)``: ``x = ox + (col + 0.5) * res``, ``y = oy + (row + 0.5) * res``.

    Raises:
        PlannerError: ``resolution_m`` is not positive or ``cells`` is not (n, 2).
    """
    _check_resolution(resolution_m)
    rc = np.asarray(cells, dtype=np.float64)
    if rc.ndim != 2 or rc.shape[1] != 2:
        raise PlannerError("cells must be an (n, 2) array of (row, col)")
    x_m = origin_xy_m[0] + (rc[:, 1] + 0.5) * resolution_m
    y_m = origin_xy_m[1] + (rc[:, 0] + 0.5) * resolution_m
    return np.stack([x_m, y_m], axis=1)


def xy_to_cell(
    xy_m: tuple[float, float],
    origin_xy_m: tuple[float, float],
    resolution_m: float,
    shape: tuple[int, int],
) -> tuple[int, int]:
    """The costmap cell containing a point.

    Args:
        xy_m: (x, y) point, metres.
        origin_xy_m: (x, y) of the costmap's minimum corner, metres.
        resolution_m: cell side, metres.
        shape: (H, W) of the costmap.

    Returns:
        (row, col) of the cell whose square contains the point.

    Raises:
        PlannerError: ``resolution_m`` is not positive or the point is outside the costmap.
    """
    _check_resolution(resolution_m)
    col = math.floor((xy_m[0] - origin_xy_m[0]) / resolution_m)
    row = math.floor((xy_m[1] - origin_xy_m[1]) / resolution_m)
    if not (0 <= row < shape[0] and 0 <= col < shape[1]):
        raise PlannerError(f"point ({xy_m[0]:.3f}, {xy_m[1]:.3f}) m is outside the costmap")
    return row, col


def distance_field_m(blocked: np.ndarray, resolution_m: float) -> np.ndarray:
    """Distance from every cell centre to the centre of the nearest blocked cell.

    Args:
        blocked: (H, W) bool, True = blocked.
        resolution_m: cell side, metres.

    Returns:
        (H, W) float64 metres (exact Euclidean); 0 on blocked cells, inf everywhere when no cell
        is blocked.

    Raises:
        PlannerError: bad grid or resolution.
    """
    grid = _check_grid(blocked)
    _check_resolution(resolution_m)
    if not grid.any():
        return np.full(grid.shape, np.inf)
    free = (~grid).astype(np.uint8)
    cells = cv2.distanceTransform(free, cv2.DIST_L2, cv2.DIST_MASK_PRECISE)
    return cells.astype(np.float64) * resolution_m


def _check_resolution(resolution_m: float) -> None:
    """PlannerError unless ``resolution_m`` is a positive finite number."""
    if not (math.isfinite(resolution_m) and resolution_m > 0):
        raise PlannerError(f"resolution_m must be positive, got {resolution_m!r}")
