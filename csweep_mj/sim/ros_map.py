"""A building's own map, as ROS ``map_server`` saves it, turned into a house scene (MJCF).

The map is a YAML file (``image, resolution, origin, negate, occupied_thresh, free_thresh,
mode``) beside a PGM or PNG image, read as ``map_server`` reads it:

- a pixel's occupancy is ``p = (255 - v) / 255`` (``v / 255`` with ``negate: 1``; the mean of
  the colour channels for a colour image); ``mode: raw`` takes ``v`` as the occupancy in percent;
  ``mode: scale`` is refused (map_server keeps its in-between occupancies as graded costs, which
  a scene of static boxes has no counterpart for);
- ``p > occupied_thresh`` is occupied, ``p < free_thresh`` free, anything between unknown;
- the image's top row is the map's maximum y: ``origin`` is the pose of the lower-left pixel's
  lower-left corner, x to the right, y up (a rotated origin, ``yaw != 0``, is refused).

The scene has a floor that spans the map, one static box per rectangle of blocked cells (runs
of cells in a row, merged with the identical runs of the rows above: a few boxes per wall, not
one per cell), a ``robot_start`` site on the free cell farthest from any obstacle, and, when
asked, the project's cubicle at a pose. Unknown cells block unless ``unknown_free``. Its costmap
at the map's resolution (``csweep costmap --resolution-m``) is the map's occupancy, cell for cell.

The other way, ``write_ros_map`` saves a costmap as ``map_server``'s ``map_saver`` does
(``csweep costmap --ros-map OUT.yaml``): a trinary PGM, occupied 0, free 254 (unknown 205, which
a costmap has none of), top row at the maximum y, and its YAML beside it, so that Nav2's map
server loads a scene's map.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import yaml

from csweep_mj.core.files import atomic_write
from csweep_mj.paths import ASSETS_DIR

CUBICLE_XML = ASSETS_DIR / "cubicle" / "cubicle.xml"
MODES = ("trinary", "scale", "raw")


class RosMapError(ValueError):
    """A map file that cannot be read, or a map that cannot make a scene."""


@dataclass(frozen=True)
class RosMap:
    """An occupancy map in the ROS convention.

    Attributes:
        occupancy: (H, W) int8, 1 occupied, 0 free, -1 unknown; row 0 at the minimum y.
        resolution_m: the side of a cell.
        origin_xy_m: the world x, y of cell (0, 0)'s lower-left corner.
        name: the map's file name without suffix.
    """

    occupancy: np.ndarray
    resolution_m: float
    origin_xy_m: tuple[float, float]
    name: str

    @property
    def extent_m(self) -> tuple[float, float]:
        """(width, height) in metres."""
        height, width = self.occupancy.shape
        return width * self.resolution_m, height * self.resolution_m


def _number(meta: dict, key: str, default: float | None, path: Path) -> float:
    value = meta.get(key, default)
    if value is None:
        raise RosMapError(f"{path}: the map has no {key!r}")
    try:
        number = float(value)
    except (TypeError, ValueError):
        raise RosMapError(f"{path}: {key} must be a number, got {value!r}") from None
    if not math.isfinite(number):
        raise RosMapError(f"{path}: {key} must be finite, got {value!r}")
    return number


def read_ros_map(path: str | Path) -> RosMap:
    """Reads a ``map_server`` map (its YAML file; the image named in it is beside it).

    Raises:
        RosMapError: a missing or malformed file, an unknown mode, a rotated origin.
    """
    path = Path(path)
    try:
        meta = yaml.safe_load(path.read_text())
    except (OSError, yaml.YAMLError) as exc:
        raise RosMapError(f"{path}: cannot read the map ({type(exc).__name__})") from None
    if not isinstance(meta, dict) or "image" not in meta:
        raise RosMapError(f"{path}: not a map_server map (no 'image')")
    resolution = _number(meta, "resolution", None, path)
    if resolution <= 0:
        raise RosMapError(f"{path}: resolution must be positive, got {resolution}")
    origin = meta.get("origin")
    if not isinstance(origin, list) or len(origin) != 3:
        raise RosMapError(f"{path}: origin must be [x, y, yaw], got {origin!r}")
    x0, y0, yaw = (_number({"origin": v}, "origin", None, path) for v in origin)
    if yaw != 0:
        raise RosMapError(f"{path}: a rotated origin (yaw {yaw}) is not supported")
    mode = str(meta.get("mode", "trinary"))
    if mode not in MODES:
        raise RosMapError(f"{path}: mode must be one of {', '.join(MODES)}, got {mode!r}")
    if mode == "scale":
        raise RosMapError(
            f"{path}: mode scale is not supported: its occupancies between the thresholds are "
            "costs, not free or blocked cells, which a scene of static boxes cannot hold; save "
            "the map in trinary or raw mode"
        )
    occupied = _number(meta, "occupied_thresh", 0.65, path)
    free = _number(meta, "free_thresh", 0.196, path)
    if not 0 <= free <= occupied <= 1:
        raise RosMapError(f"{path}: need 0 <= free_thresh <= occupied_thresh <= 1")
    image_path = path.parent / str(meta["image"])
    pixels = cv2.imread(str(image_path), cv2.IMREAD_UNCHANGED)
    if pixels is None:
        raise RosMapError(f"{path}: cannot read its image {image_path}")
    if pixels.ndim == 3:
        pixels = pixels[:, :, :3].mean(axis=2)
    values = pixels.astype(np.float64)
    if mode == "raw":
        p = values / 100.0
        unknown = (values < 0) | (values > 100)
    else:
        p = values / 255.0 if int(meta.get("negate", 0)) else (255.0 - values) / 255.0
        unknown = np.zeros(values.shape, dtype=bool)
    occupancy = np.full(values.shape, -1, dtype=np.int8)
    occupancy[(p > occupied) & ~unknown] = 1
    occupancy[(p < free) & ~unknown] = 0
    return RosMap(np.flipud(occupancy).copy(), resolution, (x0, y0), path.stem)


SAVED_OCCUPIED, SAVED_FREE, SAVED_UNKNOWN = 0, 254, 205
"""The pixel values of ``map_saver``'s trinary images."""


def write_ros_map(
    yaml_path: str | Path,
    occupancy: np.ndarray,
    resolution_m: float,
    origin_xy_m: tuple[float, float],
) -> Path:
    """Writes an occupancy grid as a ``map_server`` map: the YAML at ``yaml_path`` and the PGM
    beside it (same name, ``.pgm``), each replaced atomically, the image first.

    Args:
        yaml_path: the YAML file to write.
        occupancy: (H, W): 1 occupied, 0 free, -1 unknown; row 0 at the minimum y.
        resolution_m: the side of a cell.
        origin_xy_m: the world x, y of cell (0, 0)'s lower-left corner.

    Returns:
        The image's path.
    """
    yaml_path = Path(yaml_path)
    image_path = yaml_path.with_suffix(".pgm")
    cells = np.asarray(occupancy)
    pixels = np.full(cells.shape, SAVED_UNKNOWN, dtype=np.uint8)
    pixels[cells == 1] = SAVED_OCCUPIED
    pixels[cells == 0] = SAVED_FREE
    ok, encoded = cv2.imencode(".pgm", np.flipud(pixels))  # the top row is the maximum y
    if not ok:
        raise RosMapError(f"{image_path}: cannot encode the image")
    meta = {
        "image": image_path.name,
        "mode": "trinary",
        "resolution": float(resolution_m),
        "origin": [float(origin_xy_m[0]), float(origin_xy_m[1]), 0.0],
        "negate": 0,
        "occupied_thresh": 0.65,
        "free_thresh": 0.25,
    }
    text = yaml.safe_dump(meta, sort_keys=False)
    atomic_write(image_path, lambda handle: handle.write(encoded.tobytes()))
    atomic_write(yaml_path, lambda handle: handle.write(text.encode()))
    return image_path


def merge_boxes(blocked: np.ndarray) -> list[tuple[int, int, int, int]]:
    """Rectangles ``(row0, col0, row1, col1)`` (ends exclusive) that tile the blocked cells:
    each row's runs, merged with the same run of the row below while it continues."""
    boxes: list[tuple[int, int, int, int]] = []
    open_boxes: dict[tuple[int, int], int] = {}  # (col0, col1) -> the first row
    for row in range(blocked.shape[0] + 1):
        runs: set[tuple[int, int]] = set()
        if row < blocked.shape[0]:
            line = np.concatenate([[0], blocked[row].astype(np.int8), [0]])
            edges = np.flatnonzero(np.diff(line))
            runs = {(int(a), int(b)) for a, b in zip(edges[::2], edges[1::2], strict=True)}
        for run in sorted(set(open_boxes) - runs):
            boxes.append((open_boxes.pop(run), run[0], row, run[1]))
        for run in runs:
            open_boxes.setdefault(run, row)
    return sorted(boxes)


def start_cell(free: np.ndarray) -> tuple[int, int]:
    """The free cell farthest from any blocked cell (ties: nearest the map's centre, then the
    lowest row and column): where the robot starts.

    Raises:
        RosMapError: the map has no free cell.
    """
    if not free.any():
        raise RosMapError("the map has no free cell")
    padded = np.pad(free.astype(np.uint8), 1)  # the map's edge counts as an obstacle
    distance = cv2.distanceTransform(padded, cv2.DIST_L2, 5)[1:-1, 1:-1]
    rows, cols = np.nonzero(distance == distance.max())
    centre = (np.array(free.shape) - 1) / 2
    order = np.lexsort((cols, rows, (rows - centre[0]) ** 2 + (cols - centre[1]) ** 2))
    return int(rows[order[0]]), int(cols[order[0]])


def scene_xml(
    ros_map: RosMap,
    out_path: Path,
    wall_height_m: float = 1.0,
    unknown_free: bool = False,
    cubicle_pose: tuple[float, float, float] | None = None,
) -> str:
    """The scene's MJCF text, for a file at ``out_path`` (the cubicle is included by a path
    relative to it).

    Args:
        ros_map: the map.
        out_path: where the scene will be written.
        wall_height_m: the boxes' height.
        unknown_free: whether unknown cells are free (else they block).
        cubicle_pose: (x_m, y_m, yaw_rad) of the project's cubicle, or None for none.
    """
    res = ros_map.resolution_m
    x0, y0 = ros_map.origin_xy_m
    blocked = ros_map.occupancy == 1
    if not unknown_free:
        blocked |= ros_map.occupancy == -1
    width_m, height_m = ros_map.extent_m
    row, col = start_cell(~blocked)
    lines = [
        f"<!-- Made by csweep import-map from the ROS map {ros_map.name} ({res:g} m cells, "
        f"{ros_map.occupancy.shape[1]} x {ros_map.occupancy.shape[0]}; unknown cells "
        f"{'free' if unknown_free else 'blocked'}). -->",
        f'<mujoco model="{ros_map.name}">',
        '  <compiler angle="degree"/>',
        '  <option timestep="0.005" integrator="implicitfast"/>',
    ]
    if cubicle_pose is not None:
        relative = os.path.relpath(CUBICLE_XML, out_path.resolve().parent)
        lines += ["  <asset>", f'    <model name="cubicle_model" file="{relative}"/>', "  </asset>"]
    lines += [
        "  <worldbody>",
        '    <light directional="true" pos="0 0 10" dir="0 0 -1"/>',
        f'    <geom name="floor" type="plane" pos="{x0 + width_m / 2:.6g} '
        f'{y0 + height_m / 2:.6g} 0" size="{width_m / 2:.6g} {height_m / 2:.6g} 0.05" '
        'rgba="0.7 0.7 0.6 1"/>',
        f'    <site name="robot_start" pos="{x0 + (col + 0.5) * res:.6g} '
        f'{y0 + (row + 0.5) * res:.6g} 0" size="0.05" group="5"/>',
    ]
    for k, (r0, c0, r1, c1) in enumerate(merge_boxes(blocked)):
        cx, cy = x0 + (c0 + c1) / 2 * res, y0 + (r0 + r1) / 2 * res
        sx, sy = (c1 - c0) / 2 * res, (r1 - r0) / 2 * res
        lines.append(
            f'    <geom name="map_box_{k}" type="box" pos="{cx:.6g} {cy:.6g} '
            f'{wall_height_m / 2:.6g}" size="{sx:.6g} {sy:.6g} {wall_height_m / 2:.6g}" '
            'rgba="0.55 0.55 0.6 1"/>'
        )
    if cubicle_pose is not None:
        x_m, y_m, yaw_rad = cubicle_pose
        lines += [
            f'    <body name="cubicle" pos="{x_m:.6g} {y_m:.6g} 0" '
            f'euler="0 0 {math.degrees(yaw_rad):.6g}">',
            '      <attach model="cubicle_model" body="cubicle" prefix="cubicle/"/>',
            "    </body>",
        ]
    lines += ["  </worldbody>", "</mujoco>"]
    return "\n".join(lines) + "\n"
