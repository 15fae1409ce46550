"""A* planner: exact costs against an independent search, path validity, smoothing, metres."""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
import scipy.sparse
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays
from scipy.sparse.csgraph import dijkstra

from csweep_mj.benchmarks.planner import (
    HouseMapSpec,
    far_corners,
    house_like_grid,
    python_astar_cost,
)
from csweep_mj.sim.planner import (
    GridPath,
    NoPathError,
    PlannerError,
    astar,
    cells_to_xy_m,
    distance_field_m,
    line_of_sight,
    octile_graph,
    smooth_path,
    xy_to_cell,
)

SQRT2 = math.sqrt(2.0)


def reference_graph(blocked: np.ndarray) -> scipy.sparse.csr_matrix:
    """The 8-connected graph with the corner rule, built cell by cell (independent of the code)."""
    height, width = blocked.shape
    sources, targets, weights = [], [], []
    for row in range(height):
        for col in range(width):
            if blocked[row, col]:
                continue
            for d_row in (-1, 0, 1):
                for d_col in (-1, 0, 1):
                    nr, nc = row + d_row, col + d_col
                    if (d_row, d_col) == (0, 0) or not (0 <= nr < height and 0 <= nc < width):
                        continue
                    if blocked[nr, nc]:
                        continue
                    if d_row and d_col and (blocked[row, nc] or blocked[nr, col]):
                        continue
                    sources.append(row * width + col)
                    targets.append(nr * width + nc)
                    weights.append(SQRT2 if d_row and d_col else 1.0)
    n = height * width
    return scipy.sparse.csr_matrix((weights, (sources, targets)), shape=(n, n))


def segment_touches_cell(a: np.ndarray, b: np.ndarray, cell: np.ndarray) -> bool:
    """Exact: does the closed segment between cell centres a, b meet the closed square of cell?

    Separating-axis test in doubled integer coordinates (cell squares have half-integer sides).
    """
    p, q, centre = 2 * np.asarray(a), 2 * np.asarray(b), 2 * np.asarray(cell)
    lo, hi = centre - 1, centre + 1
    if (np.maximum(p, q) < lo).any() or (np.minimum(p, q) > hi).any():
        return False
    normal = np.array([-(q[1] - p[1]), q[0] - p[0]])
    corners = np.array([[lo[0], lo[1]], [lo[0], hi[1]], [hi[0], lo[1]], [hi[0], hi[1]]])
    side = (corners - p) @ normal
    return not ((side > 0).all() or (side < 0).all())


def check_grid_path(blocked: np.ndarray, path: GridPath, start, goal) -> None:
    """Assert the path is a valid 8-connected, corner-rule, collision-free start-to-goal path."""
    cells = path.cells
    assert tuple(cells[0]) == tuple(start)
    assert tuple(cells[-1]) == tuple(goal)
    assert not blocked[cells[:, 0], cells[:, 1]].any()
    steps = np.diff(cells, axis=0)
    assert (np.abs(steps).max(axis=1, initial=0) == 1).all()
    diagonal = (steps != 0).all(axis=1)
    for (row, col), (d_row, d_col) in zip(cells[:-1][diagonal], steps[diagonal], strict=True):
        assert not blocked[row, col + d_col] and not blocked[row + d_row, col]
    assert path.n_diagonal == int(diagonal.sum())
    assert path.n_straight == len(steps) - path.n_diagonal


grids = st.integers(1, 18).flatmap(
    lambda h: st.integers(1, 18).flatmap(
        lambda w: st.tuples(
            arrays(np.bool_, (h, w), elements=st.sampled_from([False, False, False, True])),
            st.tuples(st.integers(0, h - 1), st.integers(0, w - 1)),
            st.tuples(st.integers(0, h - 1), st.integers(0, w - 1)),
        )
    )
)


@settings(max_examples=150, deadline=None)
@given(grids)
def test_astar_cost_equals_dijkstra_and_path_is_valid(case) -> None:
    blocked, start, goal = case
    blocked = blocked.copy()
    blocked[start] = blocked[goal] = False
    width = blocked.shape[1]
    distance = dijkstra(reference_graph(blocked), indices=start[0] * width + start[1])
    expected = distance[goal[0] * width + goal[1]]
    if math.isinf(expected):
        with pytest.raises(NoPathError, match="unreachable"):
            astar(blocked, start, goal)
        return
    path = astar(blocked, start, goal)
    assert path.cost == pytest.approx(expected, rel=1e-12, abs=1e-12)
    check_grid_path(blocked, path, start, goal)


@settings(max_examples=60, deadline=None)
@given(arrays(np.bool_, st.tuples(st.integers(1, 12), st.integers(1, 12)), elements=st.booleans()))
def test_octile_graph_is_the_reference_graph(blocked) -> None:
    difference = octile_graph(blocked) - reference_graph(blocked)
    assert difference.count_nonzero() == 0


def test_open_grid_cost_is_octile_distance_and_only_path_cells_are_expanded() -> None:
    blocked = np.zeros((300, 300), dtype=bool)
    for goal in [(299, 299), (299, 150), (17, 280), (0, 299)]:
        path = astar(blocked, (0, 0), goal)
        lo, hi = sorted(goal)
        assert path.n_diagonal == lo and path.n_straight == hi - lo
        assert path.expanded_cells == len(path.cells)


def test_corner_rule_forbids_diagonal_past_a_blocked_cell() -> None:
    one_corner = np.array([[False, True], [False, False]])
    path = astar(one_corner, (0, 0), (1, 1))
    assert path.cost == 2.0 and path.n_diagonal == 0
    with pytest.raises(NoPathError, match="unreachable"):
        astar(np.array([[False, True], [True, False]]), (0, 0), (1, 1))


def test_unreachable_goal_raises_no_path_error() -> None:
    blocked = np.zeros((20, 20), dtype=bool)
    blocked[:, 10] = True
    with pytest.raises(NoPathError, match=r"goal cell \(5, 15\) is unreachable"):
        astar(blocked, (5, 2), (5, 15))


@pytest.mark.parametrize(
    ("start", "goal", "what"), [((0, 0), (3, 3), "start"), ((3, 3), (0, 0), "goal")]
)
def test_blocked_start_or_goal_raises_no_path_error(start, goal, what) -> None:
    blocked = np.zeros((5, 5), dtype=bool)
    blocked[0, 0] = True
    with pytest.raises(NoPathError, match=f"{what} cell \\(0, 0\\) is blocked"):
        astar(blocked, start, goal)


@pytest.mark.parametrize(
    ("blocked", "start", "goal", "message"),
    [
        (np.zeros((4, 4), dtype=np.uint8), (0, 0), (1, 1), "bool array"),
        (np.zeros((4, 4, 2), dtype=bool), (0, 0), (1, 1), "2-D"),
        (np.zeros((0, 4), dtype=bool), (0, 0), (1, 1), "empty"),
        (np.zeros((4, 4), dtype=bool), (0, 4), (1, 1), r"start cell \(0, 4\) is outside"),
        (np.zeros((4, 4), dtype=bool), (0, 0), (-1, 1), r"goal cell \(-1, 1\) is outside"),
        (np.zeros((4, 4), dtype=bool), (0, 0, 0), (1, 1), "pair"),
    ],
)
def test_bad_input_raises_planner_error(blocked, start, goal, message) -> None:
    with pytest.raises(PlannerError, match=message):
        astar(blocked, start, goal)


def test_start_equal_to_goal_is_a_single_cell_path() -> None:
    path = astar(np.zeros((3, 3), dtype=bool), (1, 2), (1, 2))
    assert path.cells.tolist() == [[1, 2]] and path.cost == 0.0


def test_astar_is_deterministic_across_calls_on_other_grids() -> None:
    rng = np.random.default_rng(3)
    blocked = rng.random((120, 90)) < 0.25
    blocked[0, 0] = blocked[-1, -1] = False
    first = astar(blocked, (0, 0), (119, 89))
    astar(np.zeros((300, 300), dtype=bool), (0, 0), (299, 299))  # grows the shared workspace
    astar(np.zeros((5, 5), dtype=bool), (4, 4), (0, 0))
    again = astar(blocked, (0, 0), (119, 89))
    assert np.array_equal(first.cells, again.cells)
    assert (first.n_straight, first.n_diagonal, first.expanded_cells) == (
        again.n_straight,
        again.n_diagonal,
        again.expanded_cells,
    )


def test_path_cells_are_read_only() -> None:
    path = astar(np.zeros((4, 4), dtype=bool), (0, 0), (3, 3))
    with pytest.raises(ValueError, match="read-only"):
        path.cells[0, 0] = 1


segments = st.integers(1, 14).flatmap(
    lambda h: st.integers(1, 14).flatmap(
        lambda w: st.tuples(
            arrays(np.bool_, (h, w), elements=st.sampled_from([False, False, False, True])),
            st.tuples(st.integers(0, h - 1), st.integers(0, w - 1)),
            st.tuples(st.integers(0, h - 1), st.integers(0, w - 1)),
        )
    )
)


@settings(max_examples=200, deadline=None)
@given(segments)
def test_line_of_sight_matches_exact_segment_square_geometry(case) -> None:
    blocked, a, b = case
    touched = [
        segment_touches_cell(np.array(a), np.array(b), cell) for cell in np.argwhere(blocked)
    ]
    assert line_of_sight(blocked, a, b) == (not any(touched))


def test_line_of_sight_matches_geometry_for_every_segment_and_single_obstacle_on_4x4() -> None:
    cells = [(row, col) for row in range(4) for col in range(4)]
    for obstacle in cells:
        blocked = np.zeros((4, 4), dtype=bool)
        blocked[obstacle] = True
        for a in cells:
            for b in cells:
                touched = segment_touches_cell(np.array(a), np.array(b), np.array(obstacle))
                assert line_of_sight(blocked, a, b) == (not touched), (obstacle, a, b)


def test_line_of_sight_through_a_corner_needs_all_four_cells_free() -> None:
    blocked = np.zeros((3, 3), dtype=bool)
    assert line_of_sight(blocked, (0, 0), (2, 2))
    blocked[0, 1] = True  # touches the segment only at the corner point (0.5, 0.5)
    assert not line_of_sight(blocked, (0, 0), (2, 2))
    assert line_of_sight(blocked, (1, 0), (1, 2))


@settings(max_examples=100, deadline=None)
@given(grids)
def test_smoothed_path_is_collision_free_and_not_longer(case) -> None:
    blocked, start, goal = case
    blocked = blocked.copy()
    blocked[start] = blocked[goal] = False
    try:
        path = astar(blocked, start, goal)
    except NoPathError:
        return
    waypoints = smooth_path(blocked, path.cells)
    assert tuple(waypoints[0]) == start and tuple(waypoints[-1]) == goal
    raw_index = {tuple(cell): i for i, cell in enumerate(path.cells)}
    order = [raw_index[tuple(cell)] for cell in waypoints]
    assert order == sorted(order) and len(set(order)) == len(order)
    obstacles = np.argwhere(blocked)
    for a, b in itertools.pairwise(waypoints):
        assert not any(segment_touches_cell(a, b, cell) for cell in obstacles)
    length = np.linalg.norm(np.diff(waypoints, axis=0), axis=1).sum()
    assert length <= path.cost + 1e-9


def test_smoothing_an_open_grid_path_leaves_one_segment() -> None:
    blocked = np.zeros((50, 80), dtype=bool)
    path = astar(blocked, (3, 4), (40, 70))
    assert smooth_path(blocked, path.cells).tolist() == [[3, 4], [40, 70]]


def test_smoothing_keeps_the_detour_around_a_wall() -> None:
    blocked = np.zeros((30, 30), dtype=bool)
    blocked[5:30, 15] = True
    waypoints = smooth_path(blocked, astar(blocked, (28, 2), (28, 28)).cells)
    assert len(waypoints) >= 3
    assert waypoints[:, 0].min() <= 4  # goes over the wall's top end


def test_smoothing_rejects_bad_cells() -> None:
    with pytest.raises(PlannerError, match="inside the grid"):
        smooth_path(np.zeros((4, 4), dtype=bool), np.array([[0, 0], [4, 4]]))
    with pytest.raises(PlannerError, match=r"\(n, 2\)"):
        smooth_path(np.zeros((4, 4), dtype=bool), np.zeros((0, 2), dtype=int))


@given(
    st.integers(0, 299),
    st.integers(0, 299),
    st.floats(-50, 50),
    st.floats(-50, 50),
    st.sampled_from([0.05, 0.1, 0.25]),
)
def test_cell_centres_in_metres_map_back_to_their_cells(row, col, ox, oy, resolution_m) -> None:
    xy = cells_to_xy_m(np.array([[row, col]]), (ox, oy), resolution_m)[0]
    assert xy[0] == pytest.approx(ox + (col + 0.5) * resolution_m)
    assert xy[1] == pytest.approx(oy + (row + 0.5) * resolution_m)
    assert xy_to_cell((xy[0], xy[1]), (ox, oy), resolution_m, (300, 300)) == (row, col)


def test_point_outside_the_costmap_or_bad_resolution_raises() -> None:
    with pytest.raises(PlannerError, match="outside the costmap"):
        xy_to_cell((-0.01, 1.0), (0.0, 0.0), 0.1, (300, 300))
    with pytest.raises(PlannerError, match="outside the costmap"):
        xy_to_cell((1.0, 30.0), (0.0, 0.0), 0.1, (300, 300))
    with pytest.raises(PlannerError, match="resolution_m must be positive"):
        cells_to_xy_m(np.zeros((1, 2)), (0.0, 0.0), 0.0)


def test_distance_field_is_the_exact_distance_to_the_nearest_blocked_centre() -> None:
    rng = np.random.default_rng(5)
    blocked = rng.random((25, 31)) < 0.05
    field = distance_field_m(blocked, 0.1)
    obstacles = np.argwhere(blocked)
    rows, cols = np.indices(blocked.shape)
    brute = np.min(
        np.hypot(rows[..., None] - obstacles[:, 0], cols[..., None] - obstacles[:, 1]), axis=-1
    )
    np.testing.assert_allclose(field, 0.1 * brute, rtol=1e-5, atol=1e-6)
    assert (field[blocked] == 0).all()


def test_distance_field_without_obstacles_is_infinite() -> None:
    assert np.isinf(distance_field_m(np.zeros((4, 6), dtype=bool), 0.1)).all()


def test_astar_reads_non_contiguous_grids_in_row_major_order() -> None:
    rng = np.random.default_rng(11)
    blocked = rng.random((40, 30)) < 0.1
    blocked[0, 0] = blocked[-1, -1] = False
    transposed = blocked.T  # a Fortran-ordered view
    path = astar(transposed, (0, 0), (29, 39))
    assert np.array_equal(path.cells, astar(transposed.copy(), (0, 0), (29, 39)).cells)
    check_grid_path(transposed, path, (0, 0), (29, 39))


def test_benchmark_map_is_connected_and_its_references_agree() -> None:
    spec = HouseMapSpec()
    blocked = house_like_grid(spec)
    assert np.array_equal(blocked, house_like_grid(spec))
    start, goal = far_corners(spec)
    path = astar(blocked, start, goal)
    assert path.cost == pytest.approx(python_astar_cost(blocked, start, goal), rel=1e-12)
    assert math.isinf(python_astar_cost(np.array([[False, True], [True, False]]), (0, 0), (1, 1)))
