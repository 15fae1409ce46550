"""Tests of the costmap rasteriser, against computations that do not share its geometry code.

Independent checks used here: point samples drawn inside each geom's volume (analytic inside tests
in a pose the test composes itself) must land in blocked cells, and every blocked cell must touch a
cell holding such a sample (dense sampling); polygon clipping (Sutherland-Hodgman) for the exact
overlap rule; ``mj_ray`` hits; a brute-force distance computation for inflation.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import cv2
import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csweep_mj.sim.costmap import (
    Costmap,
    CostmapConfig,
    CostmapError,
    CostmapRasterizer,
    floor_extent,
    rasterize,
    write_costmap,
)

FLOOR = '<geom name="floor" type="plane" size="2.5 2.5 0.1" pos="12.3 -4.1 0"/>'
"""The test floor stands away from the world origin: 5 m x 5 m, lower-left corner (9.8, -6.6)."""
BAND_M = (0.02, 0.45)
RESOLUTION_M = 0.1


def _compile(worldbody: str, assets: str = "") -> tuple[mujoco.MjModel, mujoco.MjData]:
    xml = f"<mujoco><asset>{assets}</asset><worldbody>{worldbody}</worldbody></mujoco>"
    model = mujoco.MjModel.from_xml_string(xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    return model, data


def _rotation(axis: tuple[float, float, float], angle_rad: float) -> np.ndarray:
    """(3, 3) rotation about ``axis`` (Rodrigues), computed here rather than by MuJoCo."""
    unit = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    cross = np.array([[0, -unit[2], unit[1]], [unit[2], 0, -unit[0]], [-unit[1], unit[0], 0]])
    return np.eye(3) + math.sin(angle_rad) * cross + (1 - math.cos(angle_rad)) * cross @ cross


def _quat(axis: tuple[float, float, float], angle_rad: float) -> str:
    unit = np.asarray(axis, dtype=np.float64) / np.linalg.norm(axis)
    w, (x, y, z) = math.cos(angle_rad / 2), (unit * math.sin(angle_rad / 2)).tolist()
    return f"{w!r} {x!r} {y!r} {z!r}"


def _quat_of(rotation: np.ndarray) -> str:
    """The MJCF quaternion of a (3, 3) rotation matrix."""
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, rotation.ravel())
    return _floats(quat)


def _floats(values: np.ndarray) -> str:
    """An MJCF number list holding ``values`` exactly."""
    return " ".join(map(repr, np.asarray(values, dtype=np.float64).ravel().tolist()))


def _cells(costmap: Costmap, xy_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows, cols) of world points, by the ROS map convention (row 0 at minimum y)."""
    ox, oy = costmap.origin_xy_m
    cols = np.floor((xy_m[:, 0] - ox) / costmap.resolution_m).astype(int)
    rows = np.floor((xy_m[:, 1] - oy) / costmap.resolution_m).astype(int)
    return rows, cols


def _volume_samples(
    inside_local: Callable[[np.ndarray], np.ndarray],
    half_box_m: np.ndarray,
    rotation: np.ndarray,
    center_m: np.ndarray,
    count: int = 200_000,
    seed: int = 0,
) -> np.ndarray:
    """(N, 3) world points inside a shape, drawn uniformly in its local bounding box."""
    rng = np.random.default_rng(seed)
    local = rng.uniform(-1, 1, size=(count, 3)) * half_box_m
    local = local[inside_local(local)]
    return local @ rotation.T + center_m


def _assert_footprint_matches(
    costmap: Costmap, samples_w: np.ndarray, floor_z_m: float = 0.0
) -> None:
    """Samples in the band lie in blocked cells; blocked cells touch a sampled cell."""
    in_band = samples_w[
        (samples_w[:, 2] > floor_z_m + BAND_M[0]) & (samples_w[:, 2] < floor_z_m + BAND_M[1])
    ]
    assert len(in_band) > 100, "the test shape barely meets the band"
    rows, cols = _cells(costmap, in_band[:, :2])
    height, width = costmap.shape
    on_grid = (rows >= 0) & (rows < height) & (cols >= 0) & (cols < width)
    assert np.all(costmap.grid[rows[on_grid], cols[on_grid]] == 1)
    sampled = np.zeros(costmap.shape, dtype=np.uint8)
    sampled[rows[on_grid], cols[on_grid]] = 1
    near_samples = cv2.dilate(sampled, np.ones((3, 3), np.uint8))
    assert np.all(near_samples[costmap.grid == 1] == 1)


def _box_inside(half_m: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
    return lambda p: np.all(np.abs(p) <= half_m, axis=1)


def _clip_area(polygon: np.ndarray, x0: float, x1: float, y0: float, y1: float) -> float:
    """Area of a convex polygon clipped to [x0, x1] x [y0, y1] (Sutherland-Hodgman)."""
    points = [tuple(p) for p in polygon]
    for axis, bound, keep_below in ((0, x0, False), (0, x1, True), (1, y0, False), (1, y1, True)):
        clipped = []
        for i, current in enumerate(points):
            previous = points[i - 1]
            inside_now = current[axis] <= bound if keep_below else current[axis] >= bound
            inside_before = previous[axis] <= bound if keep_below else previous[axis] >= bound
            if inside_now != inside_before:
                t = (bound - previous[axis]) / (current[axis] - previous[axis])
                clipped.append(tuple(previous[k] + t * (current[k] - previous[k]) for k in (0, 1)))
            if inside_now:
                clipped.append(current)
        points = clipped
        if not points:
            return 0.0
    xs, ys = np.array(points).T
    return 0.5 * abs(float(np.dot(xs, np.roll(ys, -1)) - np.dot(ys, np.roll(xs, -1))))


def _rectangle_xy(center_xy: np.ndarray, half_xy: np.ndarray, yaw_rad: float) -> np.ndarray:
    corners = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]]) * half_xy
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return corners @ np.array([[c, -s], [s, c]]).T + center_xy


def _overlap_fractions(costmap: Costmap, polygon: np.ndarray, margin_m: float) -> np.ndarray:
    """(H, W) area of the polygon inside each cell grown by ``margin_m``, over the cell's area."""
    res = costmap.resolution_m
    ox, oy = costmap.origin_xy_m
    out = np.zeros(costmap.shape)
    (x_min, y_min), (x_max, y_max) = polygon.min(axis=0), polygon.max(axis=0)
    cols = range(
        max(0, int((x_min - ox) / res) - 2), min(costmap.shape[1], int((x_max - ox) / res) + 3)
    )
    rows = range(
        max(0, int((y_min - oy) / res) - 2), min(costmap.shape[0], int((y_max - oy) / res) + 3)
    )
    for row in rows:
        for col in cols:
            x0, y0 = ox + col * res - margin_m, oy + row * res - margin_m
            size = res + 2 * margin_m
            out[row, col] = _clip_area(polygon, x0, x0 + size, y0, y0 + size) / res**2
    return out


def test_grid_covers_the_floor_wherever_it_stands():
    model, data = _compile(FLOOR + '<geom type="box" size="0.2 0.2 0.5" pos="12 -4 0.5"/>')
    costmap = rasterize(model, data)
    assert costmap.shape == (50, 50)
    assert costmap.origin_xy_m == pytest.approx((9.8, -6.6))
    assert costmap.resolution_m == RESOLUTION_M
    assert costmap.grid.dtype == np.uint8
    assert floor_extent(model, data) == pytest.approx((9.8, 14.8, -6.6, -1.6))


def test_house_sized_floor_gives_300_by_300_cells():
    floor = '<geom type="plane" size="15 15 0.1" pos="-131.7 58.2 0"/>'
    model, data = _compile(floor + '<geom type="box" size="1 1 1" pos="-131 58 1"/>')
    costmap = rasterize(model, data)
    assert costmap.shape == (300, 300)
    assert costmap.cell_to_world(0, 0) == pytest.approx((-146.65, 43.25))


def test_yawed_floor_covers_its_bounding_box():
    floor = (
        f'<geom type="plane" size="2 1 0.1" pos="3 4 0" quat="{_quat((0, 0, 1), math.pi / 2)}"/>'
    )
    model, data = _compile(floor + '<geom type="box" size="0.2 0.2 0.5" pos="3 4 0.5"/>')
    assert floor_extent(model, data) == pytest.approx((2.0, 4.0, 2.0, 6.0))
    assert rasterize(model, data).shape == (40, 20)


def test_infinite_floor_uses_the_blocking_geoms_bounding_box():
    walls = (
        '<geom type="plane" size="0 0 1"/>'
        '<geom type="box" size="2 0.05 1" pos="7 3.05 1"/>'
        '<geom type="box" size="0.05 1.5 1" pos="5.05 4.5 1"/>'
        '<geom type="box" size="0.5 0.5 0.5" pos="7 4 1.5"/>'
    )
    model, data = _compile(walls)
    assert floor_extent(model, data) == pytest.approx((5.0, 9.0, 3.0, 6.0))
    costmap = rasterize(model, data)
    assert costmap.shape == (30, 40)
    assert costmap.grid[0].all() and costmap.grid[:, 0].all()


def test_model_without_floor_or_obstacles_is_rejected():
    model, data = _compile('<geom type="plane" size="0 0 1"/>')
    with pytest.raises(CostmapError, match="no finite floor"):
        rasterize(model, data)


def test_data_without_kinematics_is_rejected():
    model, _ = _compile(FLOOR)
    with pytest.raises(CostmapError, match="mj_forward"):
        rasterize(model, mujoco.MjData(model))


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("resolution_m", 0.0),
        ("band_bottom_m", 0.5),
        ("inflation_radius_m", -0.1),
        ("cylinder_sides", 3),
        ("sphere_subdivisions", 7),
    ],
)
def test_config_rejects_bad_values(field, value):
    with pytest.raises(CostmapError):
        CostmapConfig(**{field: value})


@settings(max_examples=40, deadline=None)
@given(
    center=st.tuples(st.floats(10.3, 14.3), st.floats(-6.1, -2.1)),
    half=st.tuples(st.floats(0.02, 1.2), st.floats(0.02, 1.2)),
    yaw_rad=st.floats(-math.pi, math.pi),
)
def test_yawed_box_blocks_exactly_the_cells_it_overlaps(center, half, yaw_rad):
    box = (
        f'<geom type="box" size="{half[0]!r} {half[1]!r} 0.6" '
        f'pos="{center[0]!r} {center[1]!r} 0.6" quat="{_quat((0, 0, 1), yaw_rad)}"/>'
    )
    model, data = _compile(FLOOR + box)
    costmap = rasterize(model, data)
    blocked = costmap.grid == 1
    rectangle = _rectangle_xy(np.array(center), np.array(half), yaw_rad)
    # Overlap rule: every cell the box covers (more than 1e-4 of it) is blocked, and every blocked
    # cell touches the box (within 1e-4 of a cell).
    assert np.all(blocked[_overlap_fractions(costmap, rectangle, 0.0) > 1e-4])
    assert np.all(_overlap_fractions(costmap, rectangle, 1e-5)[blocked] > 0)
    # Every cell whose centre is inside the box is blocked.
    rows, cols = np.mgrid[0 : costmap.shape[0], 0 : costmap.shape[1]]
    centers = np.stack([cols.ravel(), rows.ravel()], axis=1) * RESOLUTION_M + 0.05
    centers += costmap.origin_xy_m
    local = (centers - center) @ _rotation((0, 0, 1), yaw_rad)[:2, :2]
    inside = np.all(np.abs(local) <= half, axis=1).reshape(costmap.shape)
    assert np.all(blocked[inside])


def _band_section_of_box(
    center: np.ndarray, half: np.ndarray, rotation: np.ndarray, band: tuple[float, float]
) -> np.ndarray:
    """(k, 2) hull of a box's part inside a height band, by vertex enumeration.

    Every vertex of box-and-slab lies on three of its eight bounding planes: solve each triple
    and keep the solutions that satisfy all eight.
    """
    normals = [rotation[:, k] for k in range(3)] * 2 + [np.array([0, 0, 1.0])] * 2
    offsets = [rotation[:, k] @ center + half[k] for k in range(3)]
    offsets += [-(rotation[:, k] @ center - half[k]) for k in range(3)] + [band[1], -band[0]]
    signs = [1] * 3 + [-1] * 3 + [1, -1]
    planes = np.array([sign * n for sign, n in zip(signs, normals, strict=True)])
    bounds = np.array(offsets)
    vertices = []
    for i in range(8):
        for j in range(i + 1, 8):
            for k in range(j + 1, 8):
                matrix = planes[[i, j, k]]
                with np.errstate(divide="ignore"):  # parallel planes: a zero pivot, det 0
                    if abs(np.linalg.det(matrix)) < 1e-9:
                        continue
                point = np.linalg.solve(matrix, bounds[[i, j, k]])
                if np.all(planes @ point <= bounds + 1e-9):
                    vertices.append(point[:2])
    points = sorted({(round(x, 12), round(y, 12)) for x, y in vertices})

    def half_hull(sequence):
        chain = []
        for point in sequence:
            while (
                len(chain) >= 2
                and (
                    (chain[-1][0] - chain[-2][0]) * (point[1] - chain[-2][1])
                    - (chain[-1][1] - chain[-2][1]) * (point[0] - chain[-2][0])
                )
                <= 0
            ):
                chain.pop()
            chain.append(point)
        return chain[:-1]

    return np.array(half_hull(points) + half_hull(points[::-1]))


@settings(max_examples=40, deadline=None)
@given(
    center=st.tuples(st.floats(10.8, 13.8), st.floats(-5.6, -2.6), st.floats(-0.2, 0.9)),
    half=st.tuples(st.floats(0.03, 0.8), st.floats(0.03, 0.8), st.floats(0.03, 0.8)),
    axis=st.tuples(st.floats(-1, 1), st.floats(-1, 1), st.floats(0.05, 1)),
    angle_rad=st.floats(0.1, 3.0),
)
def test_tilted_box_blocks_exactly_the_cells_its_band_section_overlaps(
    center, half, axis, angle_rad
):
    rotation = _rotation(axis, angle_rad)
    center, half = np.array(center), np.array(half)
    section = _band_section_of_box(center, half, rotation, BAND_M)
    pose = f'pos="{_floats(center)}" quat="{_quat_of(rotation)}"'
    box = f'<geom type="box" size="{_floats(half)}" {pose}/>'
    costmap = rasterize(*_compile(FLOOR + box))
    blocked = costmap.grid == 1
    if len(section) < 3:
        assert not blocked.any()
        return
    assert np.all(blocked[_overlap_fractions(costmap, section, 0.0) > 1e-4])
    assert np.all(_overlap_fractions(costmap, section, 1e-5)[blocked] > 0)


def test_faces_on_cell_boundaries_block_only_the_cells_between_them():
    model, data = _compile(FLOOR + '<geom type="box" size="0.1 0.25 0.5" pos="11.0 -5.0 0.5"/>')
    costmap = rasterize(model, data)
    # x in [10.9, 11.1] is columns 11-12; y in [-5.25, -4.75] is rows 13.5..18.5 -> 13-18.
    expected = np.zeros(costmap.shape, dtype=np.uint8)
    expected[13:19, 11:13] = 1
    np.testing.assert_array_equal(costmap.grid, expected)


@pytest.mark.parametrize("yaw_deg", [0.0, 17.0, 45.0, 90.0, 133.0])
def test_thin_wall_gives_a_continuous_line(yaw_deg):
    wall = (
        f'<geom type="box" size="2 0.025 1" pos="12.31 -4.07 1" '
        f'quat="{_quat((0, 0, 1), math.radians(yaw_deg))}"/>'
    )
    model, data = _compile(FLOOR + wall)
    costmap = rasterize(model, data)
    count, _ = cv2.connectedComponents(costmap.grid, connectivity=4)
    assert count == 2, "the wall's cells form one 4-connected piece"
    yaw = math.radians(yaw_deg)
    along = np.linspace(-2, 2, 401)[:, None] * (math.cos(yaw), math.sin(yaw)) + (12.31, -4.07)
    rows, cols = _cells(costmap, along)
    assert np.all(costmap.grid[rows, cols] == 1)
    # Along the x axis, this 5 cm wall lies inside one row of cells and blocks only that row.
    if yaw_deg == 0.0:
        assert set(np.flatnonzero(costmap.grid.any(axis=1))) == {25}


def test_thin_wall_inside_one_column_blocks_one_column():
    model, data = _compile(FLOOR + '<geom type="box" size="0.025 1 1" pos="11.345 -4.1 1"/>')
    costmap = rasterize(model, data)
    assert set(np.flatnonzero(costmap.grid.any(axis=0))) == {15}


def test_upright_cylinder_blocks_its_disc():
    model, data = _compile(FLOOR + '<geom type="cylinder" size="0.35 0.3" pos="11.87 -3.62 0.3"/>')
    costmap = rasterize(model, data)
    ox, oy = costmap.origin_xy_m
    for row in range(costmap.shape[0]):
        for col in range(costmap.shape[1]):
            x0, y0 = ox + col * RESOLUTION_M, oy + row * RESOLUTION_M
            nearest = (np.clip(11.87, x0, x0 + 0.1), np.clip(-3.62, y0, y0 + 0.1))
            distance = math.hypot(nearest[0] - 11.87, nearest[1] + 3.62)
            if distance < 0.35 - 1e-6:
                assert costmap.grid[row, col] == 1
            if distance > 0.35 / math.cos(math.pi / 32) + 1e-6:
                assert costmap.grid[row, col] == 0


def test_lying_capsule_blocks_its_stadium():
    rotation = _rotation((0, 0, 1), math.radians(25)) @ _rotation((0, 1, 0), math.pi / 2)
    center = np.array([12.0, -4.5, 0.2])
    capsule = (
        f'<geom type="capsule" size="0.15 0.6" pos="{center[0]} {center[1]} {center[2]}" '
        f'quat="{_quat_of(rotation)}"/>'
    )
    model, data = _compile(FLOOR + capsule)

    def inside(p: np.ndarray) -> np.ndarray:
        along = np.clip(p[:, 2], -0.6, 0.6)
        return np.hypot(p[:, 0], p[:, 1]) ** 2 + (p[:, 2] - along) ** 2 <= 0.15**2

    samples = _volume_samples(inside, np.array([0.15, 0.15, 0.75]), rotation, center)
    _assert_footprint_matches(rasterize(model, data), samples)


def test_ellipsoid_tilted_blocks_its_footprint():
    rotation = _rotation((1, 1, 0), 0.7)
    center = np.array([11.5, -3.4, 0.35])
    ellipsoid = (
        f'<geom type="ellipsoid" size="0.5 0.25 0.3" pos="{center[0]} {center[1]} {center[2]}" '
        f'quat="{_quat_of(rotation)}"/>'
    )
    model, data = _compile(FLOOR + ellipsoid)
    half = np.array([0.5, 0.25, 0.3])
    samples = _volume_samples(
        lambda p: np.sum((p / half) ** 2, axis=1) <= 1, half, rotation, center
    )
    _assert_footprint_matches(rasterize(model, data), samples)


def test_sphere_above_the_floor_blocks_only_its_section_in_the_band():
    model, data = _compile(FLOOR + '<geom type="sphere" size="0.5" pos="12.34 -4.16 0.9"/>')
    costmap = rasterize(model, data)
    samples = _volume_samples(
        lambda p: np.linalg.norm(p, axis=1) <= 0.5,
        np.full(3, 0.5),
        np.eye(3),
        np.array([12.34, -4.16, 0.9]),
    )
    _assert_footprint_matches(costmap, samples)
    # The section at the band's top has radius sqrt(0.5^2 - 0.45^2) = 0.218 m, not 0.5 m.
    blocked_xy = np.array(
        [costmap.cell_to_world(r, c) for r, c in zip(*np.nonzero(costmap.grid), strict=True)]
    )
    assert np.hypot(*(blocked_xy - (12.34, -4.16)).T).max() < 0.218 * 1.02 + 0.071


def test_tilted_board_is_clipped_to_the_band():
    rotation = _rotation((0, 1, 0), math.radians(60))
    center = np.array([12.0, -4.0, 0.9])
    board = (
        f'<geom type="box" size="1.2 0.6 0.02" pos="{center[0]} {center[1]} {center[2]}" '
        f'quat="{_quat_of(rotation)}"/>'
    )
    model, data = _compile(FLOOR + board)
    half = np.array([1.2, 0.6, 0.02])
    samples = _volume_samples(_box_inside(half), half, rotation, center, count=400_000)
    costmap = rasterize(model, data)
    _assert_footprint_matches(costmap, samples)
    # The whole board's shadow is 1.2 m long in x; the part below 0.45 m is much shorter.
    assert costmap.grid.any(axis=0).sum() < 6


def test_mesh_blocks_the_footprint_of_its_vertices():
    vertices = np.array(
        [[0, 0, 0], [1, 0, 0], [0, 0.8, 0], [0, 0, 0.6], [1, 0, 0.6], [0, 0.8, 0.6]], dtype=float
    )
    yaw = math.radians(30)
    position = np.array([11.2, -4.9, 0.0])
    mesh = '<mesh name="wedge" vertex="' + _floats(vertices) + '"/>'
    geom = (
        f'<geom type="mesh" mesh="wedge" pos="{position[0]} {position[1]} 0" '
        f'quat="{_quat((0, 0, 1), yaw)}"/>'
    )
    model, data = _compile(FLOOR + geom, assets=mesh)

    def inside(p: np.ndarray) -> np.ndarray:
        return (
            (p[:, 0] >= 0)
            & (p[:, 1] >= 0)
            & (p[:, 0] / 1 + p[:, 1] / 0.8 <= 1)
            & (p[:, 2] >= 0)
            & (p[:, 2] <= 0.6)
        )

    rng = np.random.default_rng(1)
    local = rng.uniform((0, 0, 0), (1, 0.8, 0.6), size=(200_000, 3))
    samples = local[inside(local)] @ _rotation((0, 0, 1), yaw).T + position
    _assert_footprint_matches(rasterize(model, data), samples)


def test_nested_bodies_honour_the_parents_rotation():
    parent_yaw, child_yaw = math.radians(45), math.radians(30)
    worldbody = FLOOR + (
        f'<body pos="11 -5 0" quat="{_quat((0, 0, 1), parent_yaw)}">'
        f'<body pos="1.2 0 0" quat="{_quat((0, 0, 1), child_yaw)}">'
        '<geom type="box" size="0.4 0.1 0.3" pos="0.3 0 0.3"/></body></body>'
    )
    model, data = _compile(worldbody)
    parent = _rotation((0, 0, 1), parent_yaw)
    child_origin = np.array([11, -5, 0]) + parent @ (1.2, 0, 0)
    rotation = parent @ _rotation((0, 0, 1), child_yaw)
    center = child_origin + rotation @ (0.3, 0, 0.3)
    half = np.array([0.4, 0.1, 0.3])
    samples = _volume_samples(_box_inside(half), half, rotation, center)
    _assert_footprint_matches(rasterize(model, data), samples)


@pytest.mark.parametrize(
    ("geom", "blocks"),
    [
        ('<geom type="box" size="0.3 0.3 0.2" pos="12 -4 0.65"/>', False),  # above the band
        ('<geom type="box" size="0.3 0.3 0.2" pos="12 -4 0.64"/>', True),  # dips into it
        ('<geom type="box" size="0.3 0.3 0.0075" pos="12 -4 0.0075"/>', False),  # a rug under it
        (
            '<geom type="box" size="0.3 0.3 0.5" pos="12 -4 0.5" contype="0" conaffinity="0"/>',
            False,
        ),  # visual only
        ('<geom type="box" size="0.3 0.3 0.5" pos="12 -4 0.5" contype="0" conaffinity="1"/>', True),
    ],
)
def test_geoms_block_only_when_they_collide_and_meet_the_height_band(geom, blocks):
    model, data = _compile(FLOOR + geom)
    assert bool(rasterize(model, data).grid.any()) == blocks


def test_band_is_measured_from_a_raised_floor():
    floor = '<geom type="plane" size="2.5 2.5 0.1" pos="12.3 -4.1 2"/>'
    geoms = (
        '<geom type="box" size="0.3 0.3 0.2" pos="11 -4 2.2"/>'  # on the raised floor
        '<geom type="box" size="0.3 0.3 0.2" pos="13 -4 0.2"/>'  # below it
    )
    model, data = _compile(floor + geoms)
    costmap = rasterize(model, data)
    assert costmap.floor_z_m == 2.0
    assert costmap.grid[:, :25].any() and not costmap.grid[:, 25:].any()


def test_robot_subtree_is_ignored():
    worldbody = FLOOR + (
        '<body name="robot" pos="11 -5 0.1"><freejoint/>'
        '<geom type="cylinder" size="0.25 0.1"/>'
        '<body name="wheel" pos="0 0.2 0"><geom type="sphere" size="0.08"/></body></body>'
        '<body name="robot_shelf" pos="13 -3 0"><geom type="box" size="0.3 0.3 0.4" pos="0 0 0.4"/>'
        "</body>"
    )
    model, data = _compile(worldbody)
    costmap = rasterize(model, data)
    row, col = costmap.world_to_cell(11, -5)
    assert not costmap.grid[row - 4 : row + 5, col - 4 : col + 5].any()
    assert costmap.grid[costmap.world_to_cell(13, -3)] == 1


def test_height_field_in_the_band_is_rejected():
    assets = '<hfield name="bumps" nrow="3" ncol="3" size="1 1 0.3 0.1"/>'
    model, data = _compile(FLOOR + '<geom type="hfield" hfield="bumps" pos="12 -4 0"/>', assets)
    with pytest.raises(CostmapError, match="height fields"):
        rasterize(model, data)


def test_mj_ray_hits_lie_in_blocked_cells():
    mesh = '<mesh name="tet" vertex="0 0 0  0.6 0 0  0 0.6 0  0 0 0.6"/>'
    worldbody = FLOOR + (
        f'<geom type="box" size="0.4 0.1 0.5" pos="10.8 -5.5 0.5" quat="{_quat((0, 0, 1), 0.5)}"/>'
        '<geom type="cylinder" size="0.2 0.3" pos="13.6 -5.6 0.3"/>'
        f'<geom type="capsule" size="0.1 0.5" pos="11.5 -2.6 0.3" quat="{_quat((1, 1, 0), 1.2)}"/>'
        '<geom type="ellipsoid" size="0.3 0.2 0.25" pos="13.8 -2.5 0.2"/>'
        '<geom type="sphere" size="0.3" pos="12.2 -3.0 0.65"/>'
        f'<geom type="mesh" mesh="tet" pos="12.5 -5.0 0" quat="{_quat((0, 0, 1), 2.0)}"/>'
        '<body pos="11.2 -4.0 0" euler="0 0 35"><body pos="0.5 0 0" euler="0 0 40">'
        '<geom type="box" size="0.3 0.05 0.4" pos="0.2 0 0.4"/></body></body>'
    )
    model, data = _compile(worldbody, assets=mesh)
    costmap = rasterize(model, data)
    rng = np.random.default_rng(7)
    geom_id = np.zeros(1, dtype=np.int32)
    hit_geoms = []
    for _ in range(6000):
        start = np.array([*rng.uniform((9.8, -6.6), (14.8, -1.6)), rng.uniform(0.03, 0.44)])
        heading = rng.uniform(0, 2 * math.pi)
        direction = np.array([math.cos(heading), math.sin(heading), 0.0])
        distance = mujoco.mj_ray(model, data, start, direction, None, 1, -1, geom_id)
        if distance < 0:
            continue
        hit = start + distance * direction
        rows, cols = _cells(costmap, hit[None, :2])
        if 0 <= rows[0] < costmap.shape[0] and 0 <= cols[0] < costmap.shape[1]:
            hit_geoms.append(int(geom_id[0]))
            assert costmap.grid[rows[0], cols[0]] == 1, (hit, geom_id[0])
    counts = np.bincount(hit_geoms, minlength=model.ngeom)
    assert np.all(counts[1:] >= 20), "every geom but the floor was hit often"


def _cubicle_scene(cubicle_xy: tuple[float, float], yaw_rad: float) -> str:
    return FLOOR + (
        '<geom type="box" size="2.5 0.05 1" pos="12.3 -1.65 1"/>'
        '<geom type="box" size="0.05 2.5 1" pos="9.85 -4.1 1"/>'
        f'<body name="cubicle" mocap="true" pos="{cubicle_xy[0]} {cubicle_xy[1]} 0" '
        f'quat="{_quat((0, 0, 1), yaw_rad)}">'
        '<geom type="box" size="0.6 0.03 0.6" pos="0 0.5 0.6"/>'
        '<geom type="box" size="0.4 0.3 0.375" pos="0 0 0.375"/></body>'
    )


_CUBICLE_PARTS = (
    (np.array([0.0, 0.5]), np.array([0.6, 0.03])),
    (np.zeros(2), np.array([0.4, 0.3])),
)


def _cubicle_overlap(
    costmap: Costmap, xy: np.ndarray, yaw_rad: float, margin_m: float
) -> np.ndarray:
    """(H, W) bool: cells a cubicle part at pose (xy, yaw) overlaps, grown by ``margin_m``."""
    rotation = _rotation((0, 0, 1), yaw_rad)[:2, :2]
    out = np.zeros(costmap.shape, dtype=bool)
    for offset, half in _CUBICLE_PARTS:
        rectangle = _rectangle_xy(xy + rotation @ offset, half, yaw_rad)
        out |= _overlap_fractions(costmap, rectangle, margin_m) > 0
    return out


def test_moving_the_cubicle_changes_only_where_it_was_and_where_it_is():
    start_xy, start_yaw = np.array([11.3, -5.2]), 0.4
    model, data = _compile(_cubicle_scene(tuple(start_xy), start_yaw))
    rasterizer = CostmapRasterizer(model, data)
    before = rasterizer.rasterize(data)
    new_xy, new_yaw = np.array([13.4, -3.1]), -1.1
    mocap = model.body("cubicle").mocapid[0]
    data.mocap_pos[mocap, :2] = new_xy
    data.mocap_quat[mocap] = np.array(_quat((0, 0, 1), new_yaw).split(), dtype=float)
    mujoco.mj_forward(model, data)
    after = rasterizer.rasterize(data)
    assert after.shape == before.shape and after.origin_xy_m == before.origin_xy_m

    changed = before.grid != after.grid
    was = _cubicle_overlap(before, start_xy, start_yaw, 1e-5)
    now = _cubicle_overlap(before, new_xy, new_yaw, 1e-5)
    assert not np.any(changed & ~(was | now)), "a cell changed away from the cubicle"
    clearly_was = _cubicle_overlap(before, start_xy, start_yaw, -1e-3) & ~now
    clearly_now = _cubicle_overlap(before, new_xy, new_yaw, -1e-3)
    assert clearly_was.any() and clearly_now.any()
    assert np.all(before.grid[clearly_was] == 1) and np.all(after.grid[clearly_was] == 0)
    assert np.all(after.grid[clearly_now] == 1)

    # The same cubicle pose rasterised from scratch gives the same grid.
    fresh_model, fresh_data = _compile(_cubicle_scene(tuple(new_xy), new_yaw))
    np.testing.assert_array_equal(rasterize(fresh_model, fresh_data).grid, after.grid)


UNSEEN_HOUSE = """
<mujoco model="unseen_bungalow">
  <worldbody>
    <geom name="ground" type="plane" size="6 4.5 0.1" pos="-120 75 0"/>
    <body name="shell" pos="-120 75 0">
      <geom type="box" size="6 0.06 1.3" pos="0 -4.44 1.3"/>
      <geom type="box" size="6 0.06 1.3" pos="0 4.44 1.3"/>
      <geom type="box" size="0.06 4.5 1.3" pos="-5.94 0 1.3"/>
      <geom type="box" size="0.06 4.5 1.3" pos="5.94 0 1.3"/>
      <body name="partition" pos="1 0 0" euler="0 0 90">
        <geom type="box" size="1.9 0.04 1.3" pos="-2.5 0 1.3"/>
        <geom type="box" size="1.9 0.04 1.3" pos="2.5 0 1.3"/>
      </body>
      <geom type="box" size="0.4 0.8 0.4" pos="-4.6 3 0.4" euler="0 0 20"/>
      <geom type="cylinder" size="0.3 0.05" pos="3.5 -2.5 0.75" contype="1"/>
      <geom type="box" size="0.5 0.5 0.01" pos="3.5 2.5 0.01"/>
    </body>
    <body name="robot" pos="-123 75 0.1"><freejoint/><geom type="sphere" size="0.2"/></body>
  </worldbody>
</mujoco>
"""


def test_unseen_house_marks_walls_as_obstacles_and_rooms_as_free():
    model = mujoco.MjModel.from_xml_string(UNSEEN_HOUSE)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    costmap = rasterize(model, data)
    assert costmap.shape == (90, 120)
    assert costmap.origin_xy_m == pytest.approx((-126.0, 70.5))
    along = np.linspace(0.001, 0.999, 50)
    outer = [(-126 + 12 * t, 70.56) for t in along] + [(-125.94, 70.5 + 9 * t) for t in along]
    partition = [(-119.0, 70.6 + 3.8 * t) for t in np.linspace(0, 1, 20)]
    for x, y in outer + partition:
        assert costmap.grid[costmap.world_to_cell(x, y)] == 1, (x, y)
    west_room, east_room, doorway = (-123.0, 75.0), (-116.0, 75.0), (-119.0, 75.0)
    for point in (west_room, east_room, doorway, (-116.5, 77.5), (-116.5, 72.5)):
        assert costmap.grid[costmap.world_to_cell(*point)] == 0, point
    _, labels = cv2.connectedComponents((costmap.grid == 0).astype(np.uint8), connectivity=4)
    assert labels[costmap.world_to_cell(*west_room)] == labels[costmap.world_to_cell(*east_room)]
    # Obstacles cover the walls and the cabinet, and no more than each grown by a cell all round.
    sizes_m = [(12, 0.12)] * 2 + [(0.12, 9)] * 2 + [(3.8, 0.08)] * 2 + [(1.6, 1.6)]
    blocked_m2 = costmap.grid.sum() * RESOLUTION_M**2
    assert sum(a * b for a, b in sizes_m[:-1]) < blocked_m2
    assert blocked_m2 < sum((a + 0.2) * (b + 0.2) for a, b in sizes_m)


def test_inflated_layer_matches_brute_force_square_gaps():
    rng = np.random.default_rng(3)
    grid = (rng.random((40, 55)) < 0.02).astype(np.uint8)
    grid.flags.writeable = False
    costmap = Costmap(grid, (0.0, 0.0), 0.1, 0.25, 0.0)
    rows, cols = np.nonzero(grid)
    rr, cc = np.mgrid[0:40, 0:55]
    # Gap between two unit squares: each axis offset less one cell, clamped at zero.
    gap_rows = np.maximum(np.abs(rr[..., None] - rows) - 1, 0)
    gap_cols = np.maximum(np.abs(cc[..., None] - cols) - 1, 0)
    squared = (gap_rows**2 + gap_cols**2).min(axis=2)
    obstacles = grid == 1
    for radius_m in (0.0, 0.1, 0.2, math.sqrt(5) * 0.1, 0.25, 0.55):
        expected = obstacles | (squared < (radius_m / 0.1) ** 2 - 1e-9)
        np.testing.assert_array_equal(costmap.inflated(radius_m), expected, err_msg=str(radius_m))
    np.testing.assert_array_equal(costmap.inflated(), obstacles | (squared < 6.25))
    with pytest.raises(CostmapError):
        costmap.inflated(-1.0)


def test_free_cells_keep_a_robot_sized_disc_clear_of_every_obstacle_point():
    # A one-cell post: sample every free cell's square and the post's square densely.
    grid = np.zeros((13, 13), np.uint8)
    grid[6, 6] = 1
    grid.flags.writeable = False
    for resolution_m in (0.1, 0.25):
        costmap = Costmap(grid, (0.0, 0.0), resolution_m, 0.25, 0.0)
        inflated = costmap.inflated()
        offsets = (np.linspace(0.0, 1.0, 9) * resolution_m)[:, None]
        post = np.stack(np.meshgrid(offsets + 6 * resolution_m, offsets + 6 * resolution_m))
        post = post.reshape(2, -1).T
        for row, col in zip(*np.nonzero(~inflated), strict=True):
            cell = np.stack(
                np.meshgrid(offsets + col * resolution_m, offsets + row * resolution_m)
            ).reshape(2, -1).T
            gaps = np.linalg.norm(cell[:, None, :] - post[None, :, :], axis=2)
            assert gaps.min() >= 0.25 - 1e-9, (resolution_m, row, col)
        # And the layer is no wider than it must be: each axis neighbour one gap cell further out
        # is free.
        reach = math.ceil(0.25 / resolution_m) + 1
        assert not inflated[6, 6 + reach] and inflated[6, 6 + reach - 1]


def test_world_and_cell_coordinates_round_trip():
    model, data = _compile(FLOOR + '<geom type="box" size="0.2 0.2 0.5" pos="12 -4 0.5"/>')
    costmap = rasterize(model, data)
    assert costmap.world_to_cell(9.8, -6.6) == (0, 0)
    assert costmap.world_to_cell(14.79, -1.61) == (49, 49)
    for row, col in ((0, 0), (7, 31), (49, 49)):
        assert costmap.world_to_cell(*costmap.cell_to_world(row, col)) == (row, col)
    with pytest.raises(CostmapError):
        costmap.world_to_cell(14.81, -4)
    with pytest.raises(CostmapError):
        costmap.cell_to_world(50, 0)


def test_written_files_hold_the_grid_and_a_north_up_picture(tmp_path):
    model, data = _compile(FLOOR + '<geom type="box" size="0.05 0.05 0.5" pos="10.05 -1.75 0.5"/>')
    costmap = rasterize(model, data)
    write_costmap(costmap, tmp_path / "out" / "costmap.npy", tmp_path / "out" / "costmap.png")
    np.testing.assert_array_equal(np.load(tmp_path / "out" / "costmap.npy"), costmap.grid)
    image = cv2.imread(str(tmp_path / "out" / "costmap.png"), cv2.IMREAD_GRAYSCALE)
    # The box fills cell (48, 2), near the north-west corner: near the image's top left.
    assert np.argwhere(costmap.grid).tolist() == [[48, 2]]
    assert image[1, 2] == 0
    assert image[4, 2] == 128 and image[1, 5] == 128  # 0.3 m away: inflated
    assert image[5, 2] == 255 and image[40, 40] == 255
    np.testing.assert_array_equal(image == 0, np.flipud(costmap.grid == 1))
    (tmp_path / "a_file").write_text("")
    with pytest.raises(CostmapError, match="cannot"):
        write_costmap(costmap, tmp_path / "a_file" / "costmap.npy")
    with pytest.raises(CostmapError, match="cannot write"):
        costmap.save_png(tmp_path / "a_file" / "costmap.png")
