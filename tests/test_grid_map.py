"""Map parsing and precomputed shortest paths."""

import numpy as np
import pytest

from csweep_mj.core.grid_map import (
    GridMapError,
    ShortestPaths,
    bfs_path_reference,
    load_grid_map,
    parse_grid_map,
)
from csweep_mj.core.gridworld import DEFAULT_MAP


def test_shipped_map_is_20_by_20_with_walls_and_doorways():
    grid = load_grid_map(DEFAULT_MAP)
    assert grid.shape == (20, 20)
    assert grid.blocked[0].all() and grid.blocked[-1].all()
    assert 250 < grid.free_cells.size < 400


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("###\n#.\n###\n", "ragged row 1"),
        ("###\n#x#\n###\n", "unknown character"),
        ("###\n###\n", "no free cell"),
        ("", "empty"),
        ("#####\n#.#.#\n#####\n", "unreachable from the rest: (row 1, col"),
    ],
)
def test_bad_maps_are_refused_with_the_reason(text, fragment):
    with pytest.raises(GridMapError, match=fragment.replace("(", r"\(")):
        parse_grid_map(text, name="bad")


def test_unreadable_map_file_is_a_map_error(tmp_path):
    with pytest.raises(GridMapError, match="cannot read"):
        load_grid_map(tmp_path / "missing.txt")


def test_map_hash_depends_on_content_only():
    a = parse_grid_map("###\n#.#\n###\n", name="a")
    b = parse_grid_map("###\n#.#\n###\n\n", name="b")
    c = parse_grid_map("####\n#..#\n####\n", name="c")
    assert a.sha256 == b.sha256 != c.sha256
    assert parse_grid_map(a.to_text()).sha256 == a.sha256


def test_precomputed_paths_are_shortest_4_connected_and_free():
    grid = load_grid_map(DEFAULT_MAP)
    paths = ShortestPaths.of_grid(grid)
    width = grid.shape[1]
    rng = np.random.default_rng(1)
    for src, dst in rng.choice(grid.free_cells, size=(200, 2)).tolist():
        path = paths.path(src, dst)
        reference = bfs_path_reference(grid.blocked, src, dst)  # an independent search
        assert len(path) == len(reference) == max(paths.distance(src, dst), 1)
        assert path[-1] == dst
        assert not grid.blocked.ravel()[path].any()
        steps = np.diff(np.divmod(np.concatenate([[src], path]), width), axis=1)
        if src != dst:
            assert (np.abs(steps).sum(axis=0) == 1).all()


def test_path_to_own_cell_is_a_one_second_wait():
    grid = load_grid_map(DEFAULT_MAP)
    cell = int(grid.free_cells[10])
    table = ShortestPaths.of_grid(grid).table(cell)
    j = int(np.searchsorted(grid.free_cells, cell))
    assert table.cells[j, 0] == cell and table.lengths[j] == 1 and table.duration_s[j] == 1.0
