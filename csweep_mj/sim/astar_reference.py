"""``_astar.c`` in pure Python: the same search and line of sight, result for result.

The planner takes these where the extension is not built or ``CSWEEP_NO_EXT=1`` (``extensions``).
Same functions, same arguments, same return values as the compiled module:

- ``search``: A* on the padded grid with the C's exact cost bookkeeping (integer move counts,
  costs made into doubles from them), its open-set order (lower f, then higher g rounded to
  float32, then lower padded cell index; a heap with stale entries skipped pops the same cells
  in the same order as the C's indexed heap, since those keys are unique) and its expansion
  count;
- ``line_of_sight``: the same exact integer supercover walk.
"""

from __future__ import annotations

import heapq
import math
import struct

import numpy as np

SQRT2 = math.sqrt(2.0)
_FLOAT32 = struct.Struct("f")
_MOVE_DR = (-1, 1, 0, 0, -1, -1, 1, 1)
_MOVE_DC = (0, 0, -1, 1, -1, 1, -1, 1)


def _octile_f(straight: int, diagonal: int, d_row: int, d_col: int) -> float:
    a, b = abs(d_row), abs(d_col)
    lo, hi = min(a, b), max(a, b)
    return float(straight + (hi - lo)) + float(diagonal + lo) * SQRT2


def _g_key(g: float) -> float:
    """The C breaks f ties by higher g rounded to float32 (``struct`` rounds as a C cast)."""
    return -_FLOAT32.unpack(_FLOAT32.pack(g))[0]


def search(
    blocked: bytes | memoryview | np.ndarray, height: int, width: int, start: int, goal: int
) -> tuple[int, int, bytes | None, int]:
    """``_astar.search``: (n_straight, n_diagonal, path as int64 bytes or None, expanded)."""
    grid = np.frombuffer(blocked, dtype=np.uint8).reshape(height, width)
    stride = width + 2
    padded = np.ones((height + 2, stride), dtype=bool)
    padded[1:-1, 1:-1] = grid != 0
    walls = padded.ravel().tolist()
    start_p = (start // width + 1) * stride + start % width + 1
    goal_p = (goal // width + 1) * stride + goal % width + 1
    if walls[start_p] or walls[goal_p]:
        raise ValueError("start and goal must be free cells")
    offsets = [dr * stride + dc for dr, dc in zip(_MOVE_DR, _MOVE_DC, strict=True)]
    moves = [(k >= 4, offsets[k], _MOVE_DR[k], _MOVE_DC[k]) for k in range(8)]
    goal_r, goal_c = divmod(goal_p, stride)
    n_padded = len(walls)
    straight, diagonal = [-1] * n_padded, [0] * n_padded  # -1: not reached yet
    g_best = [math.inf] * n_padded
    parent = [-1] * n_padded
    closed = bytearray(n_padded)
    straight[start_p], g_best[start_p], parent[start_p] = 0, 0.0, start_p
    sr, sc = divmod(start_p, stride)
    heap = [(_octile_f(0, 0, goal_r - sr, goal_c - sc), _g_key(0.0), start_p)]
    expanded = 0
    found = False
    while heap:
        _, neg_g, u = heapq.heappop(heap)
        if closed[u] or neg_g != _g_key(g_best[u]):
            continue  # a stale entry: the cell was queued again, cheaper
        closed[u] = 1
        expanded += 1
        if u == goal_p:
            found = True
            break
        r, c = divmod(u, stride)
        s_u, d_u = straight[u], diagonal[u]
        for is_diagonal, offset, d_row, d_col in moves:
            v = u + offset
            if walls[v] or closed[v]:
                continue
            if is_diagonal and (walls[u + d_col] or walls[u + d_row * stride]):
                continue  # the corner rule
            s, d = s_u + (not is_diagonal), d_u + is_diagonal
            g = float(s) + float(d) * SQRT2
            if straight[v] >= 0 and g >= g_best[v]:
                continue
            straight[v], diagonal[v], g_best[v], parent[v] = s, d, g, u
            f = _octile_f(s, d, goal_r - (r + d_row), goal_c - (c + d_col))
            heapq.heappush(heap, (f, _g_key(g), v))
    if not found:
        return 0, 0, None, expanded
    cells = [goal_p]
    while cells[-1] != start_p:
        cells.append(parent[cells[-1]])
    flat = [(p // stride - 1) * width + (p % stride - 1) for p in reversed(cells)]
    return straight[goal_p], diagonal[goal_p], np.array(flat, dtype=np.int64).tobytes(), expanded


def line_of_sight(
    blocked: bytes | memoryview | np.ndarray,
    height: int,
    width: int,
    r0: int,
    c0: int,
    r1: int,
    c1: int,
) -> bool:
    """``_astar.line_of_sight``: no blocked cell's closed square touches the segment."""
    grid = np.frombuffer(blocked, dtype=np.uint8)
    transpose = abs(r1 - r0) > abs(c1 - c0)
    a0, b0, a1, b1 = (r0, c0, r1, c1) if transpose else (c0, r0, c1, r1)
    if a1 < a0:
        a0, b0, a1, b1 = a1, b1, a0, b0
    da, db = a1 - a0, b1 - b0
    for a in range(a0, a1 + 1):
        lo_b = hi_b = b0
        if da > 0:
            x2_lo, x2_hi = max(2 * a - 1, 2 * a0), min(2 * a + 1, 2 * a1)
            n_a = 2 * b0 * da + db * (x2_lo - 2 * a0)
            n_b = 2 * b0 * da + db * (x2_hi - 2 * a0)
            lo_b = -((da - min(n_a, n_b)) // (2 * da))
            hi_b = (max(n_a, n_b) + da) // (2 * da)
        for b in range(lo_b, hi_b + 1):
            if grid[a * width + b if transpose else b * width + a]:
                return False
    return True
