"""ASCII grid maps and their precomputed 4-connected shortest paths.

Map format (see ``assets/grids/README.md``): one text line per grid row, top line = row 0; ``#`` is
a wall, ``.`` a free cell; every row has the same width; trailing blank lines are ignored. Every
free cell must be reachable from every other one (4-connected moves).

Cells are addressed by flat index ``row * W + col``.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass, field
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
        return "\n".join(
            "".join(WALL_CHAR if b else FREE_CHAR for b in row) for row in self.blocked
        ) + "\n"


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
    """Shortest paths from one cell to every free cell (targets in ``free_cells`` order).

    Attributes:
        cells: (n_free, max_len) int32, cells entered along each path, padded with -1; the last
            valid entry is the target. The path to the source itself is ``[src]`` (wait 1 s).
        lengths: (n_free,) int32, the number of cells entered (= seconds, at 1 cell per second).
        arrival_s: (n_free, max_len) float64, seconds after departure each cell is entered (0 pad).
        duration_s: (n_free,) float64, seconds each path takes.
    """

    cells: np.ndarray
    lengths: np.ndarray
    arrival_s: np.ndarray
    duration_s: np.ndarray


@dataclass
class ShortestPaths:
    """All-pairs 4-connected shortest paths of a static map, computed once.

    ``dist`` and ``predecessors`` come from one call of scipy's compiled BFS; the per-source path
    tables are built on first use and cached, so a decision step is a table lookup.
    """

    grid_map: GridMap
    dist: np.ndarray = field(init=False)
    _pred: np.ndarray = field(init=False, repr=False)
    _dense: np.ndarray = field(init=False, repr=False)
    _free: np.ndarray = field(init=False, repr=False)
    _tables: dict[int, GridPathTable] = field(init=False, repr=False, default_factory=dict)

    def __post_init__(self) -> None:
        blocked = self.grid_map.blocked
        self._free = np.flatnonzero(~blocked)
        self._dense = np.full(blocked.size, -1, dtype=np.int64)
        self._dense[self._free] = np.arange(self._free.size)
        dist, pred = shortest_path(
            adjacency_4(blocked), method="D", unweighted=True, return_predecessors=True
        )
        self.dist = dist.astype(np.int32)
        self._pred = pred.astype(np.int32)

    def distance(self, src_cell: int, dst_cell: int) -> int:
        """Number of moves between two free cells."""
        return int(self.dist[self._dense[src_cell], self._dense[dst_cell]])

    def table(self, src_cell: int) -> GridPathTable:
        """The (cached) paths from ``src_cell`` to every free cell."""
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
        s = int(self._dense[src_cell])
        if s < 0:
            raise ValueError(f"cell {src_cell} is not free")
        dist_row = self.dist[s]
        pred_row = self._pred[s]
        n = self._free.size
        paths: list[list[int]] = [[] for _ in range(n)]
        for j in np.argsort(dist_row, kind="stable"):
            if j == s:
                continue
            paths[j] = [*paths[pred_row[j]], int(self._free[j])]
        paths[s] = [int(src_cell)]
        lengths = np.array([len(p) for p in paths], dtype=np.int32)
        max_len = int(lengths.max())
        cells = np.full((n, max_len), -1, dtype=np.int32)
        for j, p in enumerate(paths):
            cells[j, : len(p)] = p
        steps = np.arange(1, max_len + 1, dtype=np.float64)
        arrival = np.where(cells >= 0, steps[None, :], 0.0)
        for array in (cells, lengths, arrival):
            array.setflags(write=False)
        duration = lengths.astype(np.float64)
        duration.setflags(write=False)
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
