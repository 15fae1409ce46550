"""Costmap benchmarks: rasterising a house-like model, and again after its cubicle moves.

The model is built here (it does not depend on the shipped house): a 30 m x 30 m floor standing
away from the world origin, 4 outer and 14 inner walls with doorways, 30 yawed furniture boxes,
6 cylinders, 2 lying capsules, 2 spheres and a mocap cubicle of 4 boxes: 62 blocking geoms.

The reference is the method of the issue's probe: OpenCV ``fillConvexPoly`` of the same footprint
polygons (already computed, one call per shape, 8-bit fixed point), timed in the same process. It
skips everything the rasteriser must do besides filling and marks up to 0.7 cell outside each
polygon, so the ratio shows what exactness and the geometry cost on top of bare filling.
"""

from __future__ import annotations

import itertools
import math

import cv2
import mujoco
import numpy as np

from csweep_mj.benchmarks import BenchRow, median_seconds
from csweep_mj.sim.costmap import CostmapRasterizer

TARGET_S = 0.020
"""The issue's budget for rasterising the whole house."""

_HOUSE_ORIGIN_M = (40.0, -25.0)
_SHIFT_BITS = 8


def house_xml(seed: int = 0) -> str:
    """MJCF of the benchmark house (62 blocking geoms); ``seed`` places the furniture."""
    rng = np.random.default_rng(seed)
    ox, oy = _HOUSE_ORIGIN_M
    geoms = [f'<geom type="plane" size="15 15 0.1" pos="{ox + 15} {oy + 15} 0"/>']
    # (centre x, centre y, length x, length y) in metres from the house's corner.
    walls = [(15, 0.05, 30, 0.1), (15, 29.95, 30, 0.1), (0.05, 15, 0.1, 30), (29.95, 15, 0.1, 30)]
    for x in (7.5, 15.0, 22.5):
        walls += [(x, 2.0, 0.1, 4.0), (x, 17.5, 0.1, 25.0)]
    for y in (10.0, 20.0):
        walls += [(4.0, y, 8.0, 0.1), (12.5, y, 6.0, 0.1), (19.0, y, 4.0, 0.1), (27.0, y, 6.0, 0.1)]
    for x, y, length_x, length_y in walls:
        geoms.append(
            f'<geom type="box" size="{length_x / 2} {length_y / 2} 1.25" '
            f'pos="{ox + x} {oy + y} 1.25"/>'
        )
    for _ in range(30):
        x, y = rng.uniform(1.0, 29.0, size=2)
        half_x, half_y = rng.uniform(0.2, 0.8, size=2)
        yaw_deg = rng.uniform(0, 180)
        geoms.append(
            f'<geom type="box" size="{half_x:.3f} {half_y:.3f} 0.4" '
            f'pos="{ox + x:.3f} {oy + y:.3f} 0.4" euler="0 0 {yaw_deg:.1f}"/>'
        )
    for _ in range(6):
        x, y = rng.uniform(1.0, 29.0, size=2)
        geoms.append(
            f'<geom type="cylinder" size="0.3 0.35" pos="{ox + x:.3f} {oy + y:.3f} 0.35"/>'
        )
    for _ in range(2):
        x, y = rng.uniform(1.0, 29.0, size=2)
        geoms.append(
            f'<geom type="capsule" size="0.15 0.6" pos="{ox + x:.3f} {oy + y:.3f} 0.15" '
            f'euler="0 90 {rng.uniform(0, 180):.1f}"/>'
        )
    for _ in range(2):
        x, y = rng.uniform(1.0, 29.0, size=2)
        geoms.append(f'<geom type="sphere" size="0.4" pos="{ox + x:.3f} {oy + y:.3f} 0.4"/>')
    cubicle = (
        f'<body name="cubicle" mocap="true" pos="{ox + 10} {oy + 15} 0">'
        '<geom type="box" size="1 0.03 0.6" pos="0 1 0.6"/>'
        '<geom type="box" size="1 0.03 0.6" pos="0 -1 0.6"/>'
        '<geom type="box" size="0.03 1 0.6" pos="1 0 0.6"/>'
        '<geom type="box" size="0.5 0.3 0.375" pos="-0.3 0 0.375"/></body>'
    )
    return f"<mujoco><worldbody>{''.join(geoms)}{cubicle}</worldbody></mujoco>"


def _cv2_fill(shape: tuple[int, int], polygons_cells: list[np.ndarray]) -> np.ndarray:
    """The reference: one ``cv2.fillConvexPoly`` per footprint polygon (cell-centre pixels)."""
    image = np.zeros(shape, dtype=np.uint8)
    for polygon in polygons_cells:
        fixed = np.round((polygon - 0.5) * (1 << _SHIFT_BITS)).astype(np.int32)
        cv2.fillConvexPoly(image, fixed, 1, lineType=cv2.LINE_8, shift=_SHIFT_BITS)
    return image


def _footprint_polygons(rasterizer: CostmapRasterizer, data: mujoco.MjData) -> list[np.ndarray]:
    """The hull polygon of each blocking geom's footprint, in cells from the grid's corner."""
    x_min, _, y_min, _ = rasterizer.extent_m
    resolution_m = rasterizer.resolution_m
    polygons = []
    for points_m in rasterizer.footprints_m(data):
        cells = (points_m - (x_min, y_min)) / resolution_m
        hull = cv2.convexHull(cells.astype(np.float32)).reshape(-1, 2)
        polygons.append(hull.astype(np.float64))
    return polygons


def rows(quick: bool) -> list[BenchRow]:
    """Rasterisation time of the benchmark house, and after a cubicle move, with the reference."""
    repeats = 7 if quick else 41
    model = mujoco.MjModel.from_xml_string(house_xml())
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    rasterizer = CostmapRasterizer(model, data)
    polygons = _footprint_polygons(rasterizer, data)
    reference_s = median_seconds(lambda: _cv2_fill(rasterizer.shape, polygons), repeats)
    full_s = median_seconds(lambda: rasterizer.rasterize(data), repeats)
    first_s = median_seconds(
        lambda: CostmapRasterizer(model, data).rasterize(data), max(3, repeats // 4)
    )

    cubicle = model.body("cubicle").mocapid[0]
    start_xy = data.mocap_pos[cubicle, :2].copy()
    moves = itertools.count()

    def move_and_rasterize() -> None:
        step = next(moves)
        yaw = 0.3 * step
        data.mocap_pos[cubicle, :2] = start_xy + 2.0 * np.array([math.cos(yaw), math.sin(yaw)])
        data.mocap_quat[cubicle] = (math.cos(yaw / 2), 0.0, 0.0, math.sin(yaw / 2))
        mujoco.mj_kinematics(model, data)
        rasterizer.rasterize(data)

    move_s = median_seconds(move_and_rasterize, repeats)
    reference_name = "cv2.fillConvexPoly per footprint polygon (fill only)"
    n_geoms = len(polygons)
    return [
        BenchRow(
            name=f"costmap.rasterize_s.house_{n_geoms}_geoms",
            value=full_s,
            unit="s",
            reference=reference_s,
            reference_name=reference_name,
            target=TARGET_S,
            higher_is_better=False,
        ),
        BenchRow(
            name="costmap.rasterize_s.after_cubicle_move",
            value=move_s,
            unit="s",
            reference=reference_s,
            reference_name=reference_name,
            target=TARGET_S,
            higher_is_better=False,
        ),
        BenchRow(
            name="costmap.rasterize_s.cold_with_setup",
            value=first_s,
            unit="s",
            reference=reference_s,
            reference_name=reference_name,
        ),
    ]
