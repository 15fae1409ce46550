"""ASCII grid maps and their precomputed 4-connected shortest paths.

Map format (see ``assets/grids/README.md``): one text line per grid row, top line = row 0; ``#`` is
a wall, ``.`` a free cell; every row has the same width; trailing blank lines are ignored. Every
free cell must be reachable from every other one (4-connected moves).

Cells are addressed by flat index ``row * W + col``.
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from scipy.sparse import csr_matrix
from scipy.sparse.csgraph import connected_components, shortest_path

WALL_CHAR = "#"
FREE_CHAR = "."
# Neighbour order (row delta, col delta): north, south, west, east; fixed, so paths are repeatable.
MOVES_4 = ((-1, 0), (1, 0), (0, -1), (0, 1))


class GridMapError(ValueError):
    """A map file that cannot be used (ragged rows, unknown characters, no free cell, ...)."""


@dataclass(frozen=True)
class GridMap:
    """A static occupancy grid.

    Attributes:
        blocked: (H, W) bool, True where a wall is (read-only).
        name: where the map came from (file name or a label).
        sha256: hex digest of the map's canonical text, identifying the map in checkpoints.
    """

    blocked: np.ndarray
    name: str
    sha256: str

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W)."""
        return self.blocked.shape  # type: ignore[return-value]

    @property
    def free_cells(self) -> np.ndarray:
        """(n_free,) int64 flat indices of the free cells, row-major."""
        return np.flatnonzero(~self.blocked)

    def to_text(self) -> str:
        """The canonical text of the map (the format it is loaded from)."""
        return (
            "\n".join("".join(WALL_CHAR if b else FREE_CHAR for b in row) for row in self.blocked)
            + "\n"
        )


def parse_grid_map(text: str, name: str = "<text>") -> GridMap:
    """Parses a map from its ASCII text.

    Args:
        text: the map text.
        name: a label for error messages and ``GridMap.name``.

    Returns:
        The map.

    Raises:
        GridMapError: ragged rows, unknown characters, no free cell, or free cells that cannot be
            reached from the others (their coordinates are listed).
    """
    lines = text.rstrip("\n\r ").splitlines()
    lines = [line.rstrip("\r") for line in lines]
    if not lines or not lines[0]:
        raise GridMapError(f"map {name}: empty")
    width = len(lines[0])
    for row, line in enumerate(lines):
        if len(line) != width:
            raise GridMapError(
                f"map {name}: ragged row {row} has {len(line)} characters, row 0 has {width}"
            )
        bad = set(line) - {WALL_CHAR, FREE_CHAR}
        if bad:
            raise GridMapError(
                f"map {name}: row {row} has unknown character(s) {''.join(sorted(bad))!r}"
                f" (use '{WALL_CHAR}' for walls and '{FREE_CHAR}' for free cells)"
            )
    blocked = np.array([[c == WALL_CHAR for c in line] for line in lines], dtype=bool)
    if blocked.all():
        raise GridMapError(f"map {name}: no free cell")
    _check_connected(blocked, name)
    blocked.setflags(write=False)
    canonical = "\n".join(lines) + "\n"
    digest = hashlib.sha256(canonical.encode()).hexdigest()
    return GridMap(blocked=blocked, name=name, sha256=digest)


def load_grid_map(path: str | Path) -> GridMap:
    """Loads a map file (see the module docstring for the format).

    Raises:
        GridMapError: the file cannot be read or is not a valid map.
    """
    path = Path(path)
    try:
        text = path.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        raise GridMapError(f"map {path}: cannot read ({exc.__class__.__name__}: {exc})") from None
    return parse_grid_map(text, name=path.name)


def adjacency_4(blocked: np.ndarray) -> csr_matrix:
    """4-connected adjacency between free cells, indexed by dense free-cell index (row-major)."""
    height, width = blocked.shape
    dense = np.full(blocked.size, -1, dtype=np.int64)
    free = np.flatnonzero(~blocked)
    dense[free] = np.arange(free.size)
    rows_idx, cols_idx = np.divmod(free, width)
    src, dst = [], []
    for d_row, d_col in MOVES_4:
        r2, c2 = rows_idx + d_row, cols_idx + d_col
        inside = (r2 >= 0) & (r2 < height) & (c2 >= 0) & (c2 < width)
        nb = np.full(free.size, -1, dtype=np.int64)
        nb[inside] = dense[r2[inside] * width + c2[inside]]
        ok = nb >= 0
        src.append(np.arange(free.size)[ok])
        dst.append(nb[ok])
    src_all, dst_all = np.concatenate(src), np.concatenate(dst)
    return csr_matrix(
        (np.ones(src_all.size, dtype=np.float64), (src_all, dst_all)), shape=(free.size, free.size)
    )


def _check_connected(blocked: np.ndarray, name: str) -> None:
    n_comp, labels = connected_components(adjacency_4(blocked), directed=False)
    if n_comp == 1:
        return
    main = np.bincount(labels).argmax()
    free = np.flatnonzero(~blocked)
    stray = free[labels != main]
    width = blocked.shape[1]
    listed = ", ".join(f"(row {c // width}, col {c % width})" for c in stray[:8])
    more = f" and {stray.size - 8} more" if stray.size > 8 else ""
    raise GridMapError(
        f"map {name}: {stray.size} free cell(s) unreachable from the rest: {listed}{more}"
    )


@dataclass(frozen=True)
class GridPathTable:
    """Shortest paths from one cell to every node (targets in node order).

    Attributes:
        cells: (n, max_len) int32, cells entered along each path, padded with -1; the last
            valid entry is the target. The path to the source itself is ``[src]`` (a wait).
        lengths: (n,) int32, the number of cells entered (0 for an unreachable target).
        arrival_s: (n, max_len) float64, seconds after departure each cell is entered (0 pad).
        duration_s: (n,) float64, seconds each path takes (inf for an unreachable target).
    """

    cells: np.ndarray
    lengths: np.ndarray
    arrival_s: np.ndarray
    duration_s: np.ndarray


ALL_PAIRS_BYTES_PER_PAIR = 12
"""Bytes per pair of nodes in ``ShortestPaths``: a float64 distance and an int32 predecessor."""
MAX_ALL_PAIRS_BYTES = 8 * 2**30
"""The largest all-pairs table built (8 GiB): a third of this machine's memory."""
MAX_FREE_CELLS = math.isqrt(MAX_ALL_PAIRS_BYTES // ALL_PAIRS_BYTES_PER_PAIR)
"""The most nodes a path graph may have (26,754: e.g. the 120 x 120 house grid, not 300 x 300)."""


class PathGraphTooLargeError(ValueError):
    """A map with more free cells than the all-pairs path table can hold in memory."""


def check_path_graph_size(n: int) -> None:
    """Refuses a path graph of ``n`` nodes whose all-pairs table would not fit (before any of
    it is built).

    Raises:
        PathGraphTooLargeError: more than ``MAX_FREE_CELLS`` nodes.
    """
    if n * n * ALL_PAIRS_BYTES_PER_PAIR > MAX_ALL_PAIRS_BYTES:
        raise PathGraphTooLargeError(
            f"{n:,} free cells: the all-pairs path table would take "
            f"{n * n * ALL_PAIRS_BYTES_PER_PAIR / 2**30:.1f} GiB; at most {MAX_FREE_CELLS:,} "
            "free cells are supported (use coarser cells or a smaller map)"
        )


class ShortestPaths:
    """All-pairs shortest paths over a graph whose nodes are grid cells, computed once.

    ``dist`` and the predecessors come from one call of scipy's compiled Dijkstra; the
    per-source path tables are built on first use and cached, so a decision is a table lookup.

    Args:
        graph: (n, n) sparse matrix of edge durations in seconds between nodes.
        node_cells: (n,) flat cell index of each node, ascending.
        wait_s: duration of the "path" from a node to itself (the robot waits there).
    """

    def __init__(self, graph: csr_matrix, node_cells: np.ndarray, wait_s: float = 1.0) -> None:
        self._free = np.asarray(node_cells, dtype=np.int64)
        check_path_graph_size(self._free.size)
        self._dense = {int(cell): i for i, cell in enumerate(self._free.tolist())}
        self._wait_s = float(wait_s)
        dist, pred = shortest_path(graph, method="D", return_predecessors=True)
        self.dist = dist
        self._pred = pred.astype(np.int32)
        self._tables: dict[int, GridPathTable] = {}

    @classmethod
    def of_grid(cls, grid_map: GridMap) -> ShortestPaths:
        """4-connected moves at one cell per second between the free cells of ``grid_map``."""
        return cls(adjacency_4(grid_map.blocked), grid_map.free_cells, wait_s=1.0)

    def distance(self, src_cell: int, dst_cell: int) -> float:
        """Seconds of the shortest path between two nodes' cells (inf when unreachable)."""
        return float(self.dist[self._dense[src_cell], self._dense[dst_cell]])

    def table(self, src_cell: int) -> GridPathTable:
        """The (cached) paths from ``src_cell`` to every node."""
        cached = self._tables.get(src_cell)
        if cached is not None:
            return cached
        table = self._build_table(src_cell)
        self._tables[src_cell] = table
        return table

    def path(self, src_cell: int, dst_cell: int) -> np.ndarray:
        """(L,) int32 cells entered going from ``src_cell`` to ``dst_cell`` (``[src]`` if equal)."""
        table = self.table(src_cell)
        j = self._dense[dst_cell]
        return table.cells[j, : table.lengths[j]]

    def _build_table(self, src_cell: int) -> GridPathTable:
        s = self._dense.get(int(src_cell))
        if s is None:
            raise ValueError(f"cell {src_cell} is not a node of the path graph")
        dist_row = self.dist[s]
        pred_row = self._pred[s]
        n = self._free.size
        paths: list[list[int]] = [[] for _ in range(n)]
        for j in np.argsort(dist_row, kind="stable").tolist():
            if j != s and np.isfinite(dist_row[j]):
                paths[j] = [*paths[pred_row[j]], j]
        paths[s] = [s]
        lengths = np.array([len(p) for p in paths], dtype=np.int32)
        max_len = int(lengths.max())
        nodes = np.full((n, max_len), -1, dtype=np.int64)
        for j, p in enumerate(paths):
            nodes[j, : len(p)] = p
        valid = nodes >= 0
        cells = np.where(valid, self._free[nodes], -1).astype(np.int32)
        arrival = np.where(valid, dist_row[nodes], 0.0)
        arrival[s, 0] = self._wait_s
        duration = np.where(lengths > 0, arrival[np.arange(n), np.maximum(lengths - 1, 0)], np.inf)
        for array in (cells, lengths, arrival, duration):
            array.setflags(write=False)
        return GridPathTable(cells=cells, lengths=lengths, arrival_s=arrival, duration_s=duration)


def bfs_path_reference(blocked: np.ndarray, src_cell: int, dst_cell: int) -> list[int]:
    """Pure-Python BFS from scratch: the reference the benchmark times the table lookup against.

    Returns the cells entered from ``src_cell`` to ``dst_cell`` (``[src]`` when they are equal).
    """
    if src_cell == dst_cell:
        return [src_cell]
    height, width = blocked.shape
    flat = blocked.ravel().tolist()
    parent = {src_cell: -1}
    frontier = [src_cell]
    while frontier:
        nxt = []
        for cell in frontier:
            row, col = divmod(cell, width)
            for d_row, d_col in MOVES_4:
                r2, c2 = row + d_row, col + d_col
                if 0 <= r2 < height and 0 <= c2 < width:
                    nb = r2 * width + c2
                    if not flat[nb] and nb not in parent:
                        parent[nb] = cell
                        if nb == dst_cell:
                            path = [nb]
                            while parent[path[-1]] != src_cell:
                                path.append(parent[path[-1]])
                            return path[::-1]
                        nxt.append(nb)
        frontier = nxt
    raise ValueError(f"no path from {src_cell} to {dst_cell}")
