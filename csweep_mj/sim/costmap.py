"""Rasterise a compiled MuJoCo house into an occupancy grid (ROS map conventions).

Frame: the grid covers the house's floor, the largest finite, horizontal, upward-facing plane geom
(its axis-aligned bounding box if it is yawed), or, when the only floor is an infinite plane (or
there is none; the floor height is then 0 m), the bounding box of the obstacle footprints. Its
lower-left corner ``origin_xy_m`` is the world x, y of the corner of cell ``(0, 0)``; row 0 is at
the minimum y, column 0 at the minimum x, and cell ``(row, col)`` covers
``[x0 + col * res, x0 + (col + 1) * res) x [y0 + row * res, y0 + (row + 1) * res)``, so where the
house stands in the world does not matter: a 30 m floor at 0.1 m gives 300 cells.

Blocking geoms: every non-plane geom that can collide (``contype`` or ``conaffinity`` non-zero),
outside the subtree of the body named ``CostmapConfig.robot_body``, whose exact world vertical
extent overlaps the robot's height band, the open interval ``(floor + band_bottom_m, floor +
band_top_m)`` (touching it is not overlapping). Planes never block (MuJoCo planes are infinite).

Footprint of a blocking geom: the vertical projection of the part of the geom inside the band.
Each geom is a convex polytope in its own frame: boxes exactly; meshes as MuJoCo's convex hull of
the mesh (what MuJoCo collides with; a concave mesh blocks its hull); cylinders as prisms over the
regular ``cylinder_sides``-gon circumscribing the circle; spheres and ellipsoids as an icosphere
scaled so that it contains the unit ball (1.8 % larger at the default subdivision); capsules as the
hull of two such balls. Smooth shapes are thus over-approximated, never under. The polytope is
clipped to the band (its vertices inside the band, plus its edges' crossings with the band's two
planes) and projected to x, y; the footprint is the convex hull of those points. Height fields and
SDF geoms that reach the band are rejected with :class:`CostmapError`.

Blocked-cell rule: a cell is blocked iff a footprint reaches more than ``OVERLAP_TOLERANCE_CELLS``
of a cell width into it, i.e. iff the footprint intersects the cell's square shrunk by that margin
on every side. A footprint that only touches a cell's edge leaves it free, so a wall whose faces lie
on cell boundaries blocks exactly the cells between them, and a footprint however thin blocks every
cell it passes through (a 0.05 m wall gives a 4-connected line of cells). The test is the
separating-axis theorem for the footprint and each cell square of its bounding box, in float64, per
shape (OpenCV's ``fillConvexPoly``, the obvious alternative, also marks cells up to 0.7 cell outside
a polygon because it draws the outline, so it is not used). Footprint edge normals are exact for
boxes and cylinders (from the polytope's edge directions and face normals); for the other shapes
they come from a float32 convex hull, which can move the rule's boundary by about 1e-5 cell.

Moving the cubicle: :class:`CostmapRasterizer` keeps each geom's polytope and the grid frame, and a
full rasterisation of a 60-geom house takes a few milliseconds (``csweep_mj.benchmarks.costmap``,
target 20 ms), so re-rasterising after a move is the same call, and there is one code path.
"""

from __future__ import annotations

import io
import math
from dataclasses import dataclass
from functools import cache
from pathlib import Path

import cv2
import mujoco
import numpy as np
import trimesh

OVERLAP_TOLERANCE_CELLS = 1e-6
"""How far (in cell widths) a footprint must reach into a cell to block it."""

OBSTACLE_VALUE = 1
PNG_FREE = 255
PNG_INFLATED = 128
PNG_OBSTACLE = 0

_HORIZONTAL_COS = 1.0 - 1e-9
_MAX_PAIRWISE_VERTICES = 512
_GT = mujoco.mjtGeom


MAX_COSTMAP_CELLS = 4_000_000
"""The most cells a costmap may have (2,000 x 2,000, e.g. 100 m at 5 cm; the house has 90,000
at 0.1 m): the world, its planner and distance fields keep about a hundred bytes a cell, so this
bounds them near half a GiB, and a finer cell or a larger floor is refused before allocating."""


class CostmapError(ValueError):
    """A model, pose or argument from which no costmap can be made."""


@dataclass(frozen=True)
class CostmapConfig:
    """Tunables of the costmap rasteriser."""

    resolution_m: float = 0.1
    """Edge length of one square cell."""
    band_bottom_m: float = 0.02
    """Bottom of the robot's height band, above the floor; geoms wholly below it are ignored."""
    band_top_m: float = 0.45
    """Top of the robot's height band, above the floor; geoms wholly above it are ignored."""
    inflation_radius_m: float = 0.25
    """Default radius of the inflated layer: the robot's radius (see :meth:`Costmap.inflated`)."""
    robot_body: str = "robot"
    """Name of the robot's root body; its whole subtree is left out."""
    cylinder_sides: int = 32
    """Sides of the circumscribed polygon that stands in for a cylinder's circular section."""
    sphere_subdivisions: int = 2
    """Icosphere subdivisions of the polytope that stands in for spheres, ellipsoids, capsules."""

    def __post_init__(self) -> None:
        if not self.resolution_m > 0:
            raise CostmapError(f"resolution_m must be > 0, got {self.resolution_m}")
        if not 0 <= self.band_bottom_m < self.band_top_m:
            raise CostmapError(
                f"need 0 <= band_bottom_m < band_top_m, got {self.band_bottom_m}, {self.band_top_m}"
            )
        if not self.inflation_radius_m >= 0:
            raise CostmapError(f"inflation_radius_m must be >= 0, got {self.inflation_radius_m}")
        if self.cylinder_sides < 6:
            raise CostmapError(f"cylinder_sides must be >= 6, got {self.cylinder_sides}")
        if not 0 <= self.sphere_subdivisions <= 4:
            raise CostmapError(
                f"sphere_subdivisions must be in 0..4, got {self.sphere_subdivisions}"
            )


@dataclass(frozen=True, eq=False)
class Costmap:
    """An occupancy grid in ROS map conventions (see the module docstring).

    Attributes:
        grid: (H, W) uint8, read-only; 1 = obstacle, 0 = free; row 0 at the minimum y.
        origin_xy_m: world (x, y) of the lower-left corner of cell (0, 0).
        resolution_m: edge length of one cell.
        inflation_radius_m: default radius for :meth:`inflated` and :meth:`save_png`.
        floor_z_m: world height of the floor the height band was measured from.
    """

    grid: np.ndarray
    origin_xy_m: tuple[float, float]
    resolution_m: float
    inflation_radius_m: float
    floor_z_m: float

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the grid."""
        return int(self.grid.shape[0]), int(self.grid.shape[1])

    def world_to_cell(self, x_m: float, y_m: float) -> tuple[int, int]:
        """The (row, col) of the cell containing world point (x_m, y_m).

        Raises:
            CostmapError: the point lies outside the grid.
        """
        col = math.floor((x_m - self.origin_xy_m[0]) / self.resolution_m)
        row = math.floor((y_m - self.origin_xy_m[1]) / self.resolution_m)
        height, width = self.shape
        if not (0 <= row < height and 0 <= col < width):
            raise CostmapError(f"point ({x_m}, {y_m}) m lies outside the costmap")
        return row, col

    def cell_to_world(self, row: int, col: int) -> tuple[float, float]:
        """World (x, y) of the centre of cell (row, col).

        Raises:
            CostmapError: the cell lies outside the grid.
        """
        height, width = self.shape
        if not (0 <= row < height and 0 <= col < width):
            raise CostmapError(f"cell ({row}, {col}) lies outside the {height}x{width} costmap")
        return (
            self.origin_xy_m[0] + (col + 0.5) * self.resolution_m,
            self.origin_xy_m[1] + (row + 0.5) * self.resolution_m,
        )

    def inflated(self, radius_m: float | None = None) -> np.ndarray:
        """Cells some point of which lies closer than ``radius_m`` to an obstacle cell.

        Distances are between the cells' squares, not their centres: a free cell is one whose
        every point lies at least ``radius_m`` from every obstacle cell. Obstacle cells cover
        every footprint (the blocked-cell rule), so a disc of that radius centred anywhere in a
        free cell touches no obstacle, at any cell size. (A centre-to-centre rule, ROS
        costmap_2d's, leaves a cell diagonal to an obstacle free with a clearance of half a
        diagonal less: at 0.25 m cells, 0.18 m against a 0.25 m robot, which then grazes wall
        ends.)

        The gap between two squares is the centre distance with each axis offset shortened by
        one cell (clamped at 0), which is the centre distance to the nearest cell of the
        obstacles grown by one cell all round (8-neighbours); so the layer is an exact Euclidean
        distance transform of that grown grid.

        Args:
            radius_m: inflation radius; None uses ``inflation_radius_m``.

        Returns:
            (H, W) bool: True for obstacle cells and for cells whose square lies closer than
            ``radius_m`` to an obstacle cell's square.
        """
        radius_m = self.inflation_radius_m if radius_m is None else radius_m
        if not radius_m >= 0:
            raise CostmapError(f"inflation radius must be >= 0, got {radius_m}")
        obstacles = self.grid == OBSTACLE_VALUE
        if not obstacles.any():
            return obstacles
        grown = cv2.dilate(
            obstacles.astype(np.uint8), np.ones((3, 3), np.uint8), borderValue=0
        ).astype(bool)
        dist_cells = cv2.distanceTransform(
            (~grown).astype(np.uint8), cv2.DIST_L2, cv2.DIST_MASK_PRECISE
        )
        # Squared gaps are integers; rounding removes the float32 error exactly.
        gap2_cells = np.rint(dist_cells.astype(np.float64) ** 2)
        radius_cells = radius_m / self.resolution_m
        return obstacles | (gap2_cells < radius_cells * radius_cells * (1 - 1e-12))

    def save_npy(self, path: str | Path) -> None:
        """Write the (H, W) uint8 grid (1 = obstacle, 0 = free, row 0 at minimum y) as .npy.

        Raises:
            CostmapError: the file cannot be written.
        """
        buffer = io.BytesIO()
        np.save(buffer, np.ascontiguousarray(self.grid))
        _write_bytes(Path(path), buffer.getvalue())

    def save_png(self, path: str | Path, radius_m: float | None = None) -> None:
        """Write an image: free white, obstacle black, inflated-only grey.

        The image is flipped vertically so north (+y) is up: image row 0 is grid row H-1.

        Args:
            path: output file, written as 8-bit grey PNG whatever its suffix.
            radius_m: inflation radius of the grey layer; None uses ``inflation_radius_m``.

        Raises:
            CostmapError: the file cannot be written.
        """
        image = np.full(self.shape, PNG_FREE, dtype=np.uint8)
        image[self.inflated(radius_m)] = PNG_INFLATED
        image[self.grid == OBSTACLE_VALUE] = PNG_OBSTACLE
        _, encoded = cv2.imencode(".png", np.flipud(image))
        _write_bytes(Path(path), encoded.tobytes())


@dataclass(frozen=True)
class _Polytope:
    """A convex polytope in a geom's frame.

    Attributes:
        vertices: (n, 3) float64.
        edges: (m, 2) int64 vertex pairs; every edge is a segment inside the polytope, and the
            edges include all true edges.
        edge_directions: (d, 3) float64 directions of all its edges, or None; with
            ``face_normals`` they give every edge normal of a band footprint in closed form.
        face_normals: (f, 3) float64 normals of all its faces, or None (then each footprint's
            edge normals come from its convex hull).
    """

    vertices: np.ndarray
    edges: np.ndarray
    edge_directions: np.ndarray | None = None
    face_normals: np.ndarray | None = None


@dataclass(frozen=True)
class _ShapeGroup:
    """Candidate geoms of one type whose polytopes share one topology (same vertex count, edges).

    Attributes:
        geom_type: the MuJoCo geom type of every member.
        geoms: (G,) int64 geom ids.
        vertices: (G, n, 3) float64 polytope vertices, each in its geom's frame.
        edges: (m, 2) int64 edges, shared by all members.
        edge_directions: (d, 3) float64 shared edge directions, or None (see ``_Polytope``).
        face_normals: (f, 3) float64 shared face normals, or None.
    """

    geom_type: int
    geoms: np.ndarray
    vertices: np.ndarray
    edges: np.ndarray
    edge_directions: np.ndarray | None
    face_normals: np.ndarray | None


@dataclass(frozen=True)
class _Sections:
    """Band footprints of some geoms: the hull of each geom's valid points is its footprint.

    Attributes:
        points: (G, K, 2) float64 x, y (metres in the world, or cells from the grid's corner).
        valid: (G, K) bool, which points belong to the footprint.
        axes: (G, A, 2) float64 unit axes including every footprint edge normal, x and y; or
            None when they must come from each footprint's hull.
    """

    points: np.ndarray
    valid: np.ndarray
    axes: np.ndarray | None


@dataclass(frozen=True)
class _Floor:
    """The floor: its height and, when finite, its world xy extent (x_min, x_max, y_min, y_max)."""

    z_m: float
    extent_m: tuple[float, float, float, float] | None


class CostmapRasterizer:
    """Rasterises one model again and again, keeping its geoms' polytopes and the grid frame.

    The frame (origin, shape) is fixed from the data given at construction, so a cubicle moved later
    never changes the grid's shape even when the floor is infinite.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        config: CostmapConfig | None = None,
        only_geoms: np.ndarray | None = None,
    ) -> None:
        """Prepare the rasteriser.

        Args:
            model: the compiled model.
            data: its data after ``mj_forward`` (or ``mj_kinematics``), giving the floor's pose.
            config: tunables; None uses the defaults.
            only_geoms: rasterise these geoms alone (e.g. the cubicle's), in the frame that all
                blocking geoms give; None: every blocking geom.

        Raises:
            CostmapError: no floor and no blocking geom, an unsupported geom type in the band, or
                data without kinematics.
        """
        self._model = model
        self._config = CostmapConfig() if config is None else config
        _check_kinematics(model, data)
        self._floor = _find_floor(model, data)
        candidates = _candidate_geoms(model, self._config.robot_body)
        self._groups, self._unsupported = _shape_groups(model, candidates, self._config)
        if self._floor.extent_m is not None:
            extent = self._floor.extent_m
        else:
            sections = self._sections(data)
            if not sections:
                raise CostmapError(
                    "model has no finite floor plane and no geom blocking the robot's height band"
                )
            points = np.concatenate([part.points[part.valid] for part in sections])
            x_min, y_min = points.min(axis=0)
            x_max, y_max = points.max(axis=0)
            extent = (float(x_min), float(x_max), float(y_min), float(y_max))
        self._extent = extent
        if only_geoms is not None:
            kept = np.intersect1d(candidates, np.asarray(only_geoms, dtype=np.int64))
            self._groups, self._unsupported = _shape_groups(model, kept, self._config)
        resolution_m = self._config.resolution_m
        self._shape = (
            _cell_count(extent[3] - extent[2], resolution_m),
            _cell_count(extent[1] - extent[0], resolution_m),
        )
        cells = self._shape[0] * self._shape[1]
        if cells > MAX_COSTMAP_CELLS:
            raise CostmapError(
                f"a costmap of {self._shape[0]:,} x {self._shape[1]:,} cells ({resolution_m:g} m "
                f"cells on {extent[1] - extent[0]:g} x {extent[3] - extent[2]:g} m) is over the "
                f"budget of {MAX_COSTMAP_CELLS:,} cells: use a coarser --resolution-m"
            )

    @property
    def extent_m(self) -> tuple[float, float, float, float]:
        """World (x_min, x_max, y_min, y_max) the grid covers (from its lower-left corner)."""
        return self._extent

    @property
    def shape(self) -> tuple[int, int]:
        """(H, W) of the grids this rasteriser makes."""
        return self._shape

    @property
    def resolution_m(self) -> float:
        """Edge length of one cell."""
        return self._config.resolution_m

    def footprints_m(self, data: mujoco.MjData) -> list[np.ndarray]:
        """World footprints of the blocking geoms in the pose held by ``data``.

        Returns:
            One (k, 2) float64 array of world x, y points per blocking geom; the convex hull of
            each is that geom's footprint.
        """
        _check_kinematics(self._model, data)
        return [
            points[valid]
            for part in self._sections(data)
            for points, valid in zip(part.points, part.valid, strict=True)
        ]

    def rasterize(self, data: mujoco.MjData) -> Costmap:
        """The costmap of the model in the pose held by ``data`` (after ``mj_forward``).

        Raises:
            CostmapError: ``data`` has no kinematics, or a height field/SDF reaches the band.
        """
        _check_kinematics(self._model, data)
        resolution_m = self._config.resolution_m
        origin = np.array([self._extent[0], self._extent[2]])
        sections = [
            _Sections((part.points - origin) / resolution_m, part.valid, part.axes)
            for part in self._sections(data)
        ]
        grid = _fill_sections(self._shape, sections)
        grid.flags.writeable = False
        return Costmap(
            grid=grid,
            origin_xy_m=(float(origin[0]), float(origin[1])),
            resolution_m=resolution_m,
            inflation_radius_m=self._config.inflation_radius_m,
            floor_z_m=self._floor.z_m,
        )

    def _sections(self, data: mujoco.MjData) -> list[_Sections]:
        """World band footprints of the blocking geoms, one entry per shape group that has any."""
        band_lo = self._floor.z_m + self._config.band_bottom_m
        band_hi = self._floor.z_m + self._config.band_top_m
        if len(self._unsupported):
            z_lo, z_hi = _aabb_vertical_extents(self._model, data, self._unsupported)
            reaching = self._unsupported[(z_lo < band_hi) & (z_hi > band_lo)]
            if len(reaching):
                geom = int(reaching[0])
                type_name = _GT(int(self._model.geom_type[geom])).name
                raise CostmapError(
                    f"geom {_geom_label(self._model, geom)} of type {type_name} reaches the "
                    "robot's height band; height fields and SDF geoms are not supported"
                )
        sections = []
        for group in self._groups:
            rotations = data.geom_xmat[group.geoms].reshape(-1, 3, 3)
            vertices_w = group.vertices @ rotations.transpose(0, 2, 1)
            vertices_w += data.geom_xpos[group.geoms][:, None, :]
            center_z = data.geom_xpos[group.geoms, 2]
            z_lo, z_hi = _vertical_extents(self._model, group, rotations, center_z, vertices_w)
            blocking = (z_lo < band_hi) & (z_hi > band_lo)
            if not blocking.any():
                continue
            points, valid = _band_sections(vertices_w[blocking], group.edges, band_lo, band_hi)
            axes = _closed_form_axes(group, rotations[blocking])
            keep = valid.any(axis=1)
            points, valid = _compacted(points[keep], valid[keep])
            sections.append(_Sections(points, valid, None if axes is None else axes[keep]))
        return sections


def rasterize(
    model: mujoco.MjModel, data: mujoco.MjData, config: CostmapConfig | None = None
) -> Costmap:
    """The costmap of ``model`` in the pose held by ``data`` (after ``mj_forward``).

    Args:
        model: the compiled model.
        data: its data after ``mj_forward``.
        config: tunables; None uses the defaults.

    Returns:
        The costmap; see the module docstring for the frame and the blocked-cell rule.

    Raises:
        CostmapError: see :class:`CostmapRasterizer`.
    """
    return CostmapRasterizer(model, data, config).rasterize(data)


def floor_extent(
    model: mujoco.MjModel, data: mujoco.MjData, config: CostmapConfig | None = None
) -> tuple[float, float, float, float]:
    """World (x_min, x_max, y_min, y_max) of the floor the costmap covers.

    The largest finite horizontal plane's axis-aligned extent, else the bounding box of the
    blocking geoms' footprints.

    Raises:
        CostmapError: no finite floor and no blocking geom.
    """
    rasterizer = CostmapRasterizer(model, data, config)
    return rasterizer.extent_m


def write_costmap(costmap: Costmap, out_npy: str | Path, png: str | Path | None = None) -> None:
    """Write the grid as .npy and, when ``png`` is given, the picture (north up) as well.

    Parent folders are created as needed.
    """
    for path in (out_npy, png):
        if path is not None:
            try:
                Path(path).parent.mkdir(parents=True, exist_ok=True)
            except OSError as error:
                raise CostmapError(f"cannot create the folder of {path}: {error}") from error
    costmap.save_npy(out_npy)
    if png is not None:
        costmap.save_png(png)


def _write_bytes(path: Path, payload: bytes) -> None:
    try:
        path.write_bytes(payload)
    except OSError as error:
        raise CostmapError(f"cannot write {path}: {error.strerror or error}") from error


def _cell_count(length_m: float, resolution_m: float) -> int:
    """Cells needed to cover ``length_m`` (at least one); 30 m / 0.1 m gives 300, not 301."""
    return max(1, math.ceil(length_m / resolution_m - 1e-9))


def _geom_label(model: mujoco.MjModel, geom: int) -> str:
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom)
    return repr(name) if name else f"#{geom}"


def _check_kinematics(model: mujoco.MjModel, data: mujoco.MjData) -> None:
    """Raise unless ``data`` belongs to ``model`` and holds computed geom poses."""
    if data.geom_xmat.shape[0] != model.ngeom:
        raise CostmapError("data does not belong to this model (geom counts differ)")
    if not np.all(np.any(data.geom_xmat != 0, axis=1)):
        raise CostmapError("data holds no geom poses: call mujoco.mj_forward first")


def _find_floor(model: mujoco.MjModel, data: mujoco.MjData) -> _Floor:
    """The largest finite horizontal plane, else the first infinite one, else z = 0 and infinite."""
    best_area = -1.0
    floor = _Floor(z_m=0.0, extent_m=None)
    infinite: _Floor | None = None
    for geom in np.flatnonzero(model.geom_type == _GT.mjGEOM_PLANE):
        rotation = data.geom_xmat[geom].reshape(3, 3)
        if rotation[2, 2] < _HORIZONTAL_COS:
            continue
        z_m = float(data.geom_xpos[geom, 2])
        half_x, half_y = model.geom_size[geom, :2]
        if half_x > 0 and half_y > 0:
            if 4 * half_x * half_y > best_area:
                best_area = 4 * half_x * half_y
                corners = np.array([[sx * half_x, sy * half_y] for sx in (-1, 1) for sy in (-1, 1)])
                corners_w = corners @ rotation[:2, :2].T + data.geom_xpos[geom, :2]
                (x_min, y_min), (x_max, y_max) = corners_w.min(axis=0), corners_w.max(axis=0)
                floor = _Floor(z_m, (float(x_min), float(x_max), float(y_min), float(y_max)))
        elif infinite is None:
            infinite = _Floor(z_m, None)
    if floor.extent_m is None and infinite is not None:
        return infinite
    return floor


def _candidate_geoms(model: mujoco.MjModel, robot_body: str) -> np.ndarray:
    """(k,) int: collision-capable non-plane geoms outside the robot's subtree."""
    robot = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, robot_body)
    in_robot = np.zeros(model.nbody, dtype=bool)
    if robot >= 0:
        # Bodies are numbered so that every parent precedes its children.
        for body in range(model.nbody):
            in_robot[body] = body == robot or (body > 0 and in_robot[model.body_parentid[body]])
    collides = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    keep = collides & (model.geom_type != _GT.mjGEOM_PLANE) & ~in_robot[model.geom_bodyid]
    return np.flatnonzero(keep)


def _shape_groups(
    model: mujoco.MjModel, candidates: np.ndarray, config: CostmapConfig
) -> tuple[list[_ShapeGroup], np.ndarray]:
    """Candidates grouped by polytope topology, and (u,) int64 height field / SDF geoms."""
    members: dict[tuple[int, int], list[tuple[int, _Polytope]]] = {}
    unsupported = []
    for geom in (int(g) for g in candidates):
        geom_type = int(model.geom_type[geom])
        if geom_type in (_GT.mjGEOM_HFIELD, _GT.mjGEOM_SDF):
            unsupported.append(geom)
            continue
        mesh = int(model.geom_dataid[geom]) if geom_type == _GT.mjGEOM_MESH else -1
        polytope = _geom_polytope(model, geom, config)
        members.setdefault((geom_type, mesh), []).append((geom, polytope))
    groups = [
        _ShapeGroup(
            geom_type=geom_type,
            geoms=np.array([geom for geom, _ in entries], dtype=np.int64),
            vertices=np.stack([polytope.vertices for _, polytope in entries]),
            edges=entries[0][1].edges,
            edge_directions=entries[0][1].edge_directions,
            face_normals=entries[0][1].face_normals,
        )
        for (geom_type, _), entries in members.items()
    ]
    return groups, np.array(unsupported, dtype=np.int64)


def _vertical_extents(
    model: mujoco.MjModel,
    group: _ShapeGroup,
    rotations: np.ndarray,
    center_z: np.ndarray,
    vertices_w: np.ndarray,
) -> tuple[np.ndarray, np.ndarray]:
    """Exact world (z_min, z_max), each (G,), of a group's geoms (not of their polytopes).

    Args:
        model: the compiled model.
        group: the geoms.
        rotations: (G, 3, 3) their world rotations.
        center_z: (G,) their world heights.
        vertices_w: (G, n, 3) their polytopes' world vertices (exact for boxes and meshes).
    """
    z_w = vertices_w[:, :, 2]
    if group.geom_type in (_GT.mjGEOM_BOX, _GT.mjGEOM_MESH):
        return z_w.min(axis=1), z_w.max(axis=1)
    size = model.geom_size[group.geoms]
    z_row = rotations[:, 2, :]
    if group.geom_type == _GT.mjGEOM_SPHERE:
        half = size[:, 0]
    elif group.geom_type == _GT.mjGEOM_ELLIPSOID:
        half = np.linalg.norm(z_row * size, axis=1)
    else:
        axis_z = np.abs(z_row[:, 2])
        across = 1.0 if group.geom_type == _GT.mjGEOM_CAPSULE else np.sqrt(1 - axis_z**2)
        half = axis_z * size[:, 1] + size[:, 0] * across
    return center_z - half, center_z + half


def _aabb_vertical_extents(
    model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World (z_min, z_max), each (G,), of geoms' bounding boxes (``geom_aabb`` is geom-frame)."""
    z_rows = data.geom_xmat[geoms][:, 6:9]
    aabb = model.geom_aabb[geoms]
    center_z = data.geom_xpos[geoms, 2] + np.einsum("gj,gj->g", z_rows, aabb[:, :3])
    half = np.einsum("gj,gj->g", np.abs(z_rows), aabb[:, 3:])
    return center_z - half, center_z + half


def _mesh_vertices(model: mujoco.MjModel, geom: int) -> np.ndarray:
    mesh = int(model.geom_dataid[geom])
    start = int(model.mesh_vertadr[mesh])
    return model.mesh_vert[start : start + int(model.mesh_vertnum[mesh])].astype(np.float64)


def _geom_polytope(model: mujoco.MjModel, geom: int, config: CostmapConfig) -> _Polytope | None:
    """The polytope standing in for a geom in its frame; None for height fields and SDFs."""
    geom_type = int(model.geom_type[geom])
    size = model.geom_size[geom].astype(np.float64)
    if geom_type == _GT.mjGEOM_BOX:
        unit = _unit_box()
        return _Polytope(unit.vertices * size, unit.edges, unit.edge_directions, unit.face_normals)
    if geom_type == _GT.mjGEOM_CYLINDER:
        return _prism(config.cylinder_sides, float(size[0]), float(size[1]))
    if geom_type in (_GT.mjGEOM_SPHERE, _GT.mjGEOM_ELLIPSOID):
        ball = _unit_ball(config.sphere_subdivisions)
        scale = size if geom_type == _GT.mjGEOM_ELLIPSOID else np.full(3, size[0])
        return _Polytope(ball.vertices * scale, ball.edges)
    if geom_type == _GT.mjGEOM_CAPSULE:
        return _capsule(config.sphere_subdivisions, float(size[0]), float(size[1]))
    if geom_type == _GT.mjGEOM_MESH:
        return _mesh_polytope(model, geom)
    return None


@cache
def _unit_box() -> _Polytope:
    """The cube [-1, 1]^3: 8 corners, 12 edges."""
    corners = np.array(
        [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64
    )
    edges = [
        (i, j)
        for i in range(8)
        for j in range(i + 1, 8)
        if np.count_nonzero(corners[i] != corners[j]) == 1
    ]
    axes = np.eye(3)
    return _Polytope(corners, np.array(edges, dtype=np.int64), axes, axes)


@cache
def _unit_ball(subdivisions: int) -> _Polytope:
    """An icosphere scaled so each face plane is at distance >= 1: it contains the unit ball."""
    sphere = trimesh.creation.icosphere(subdivisions=subdivisions, radius=1.0)
    vertices = np.asarray(sphere.vertices, dtype=np.float64)
    faces = np.asarray(sphere.faces)
    a, b, c = vertices[faces[:, 0]], vertices[faces[:, 1]], vertices[faces[:, 2]]
    normals = np.cross(b - a, c - a)
    normals /= np.linalg.norm(normals, axis=1, keepdims=True)
    min_face_distance = float(np.abs(np.einsum("ij,ij->i", normals, a)).min())
    edges = np.asarray(sphere.edges_unique, dtype=np.int64)
    return _Polytope(vertices / min_face_distance, edges)


def _prism(sides: int, radius_m: float, half_height_m: float) -> _Polytope:
    """A prism along z over the regular polygon circumscribing a circle of ``radius_m``."""
    angles = 2 * np.pi * np.arange(sides) / sides
    ring = radius_m / math.cos(math.pi / sides) * np.stack([np.cos(angles), np.sin(angles)], 1)
    vertices = np.concatenate(
        [np.column_stack([ring, np.full(sides, z)]) for z in (-half_height_m, half_height_m)]
    )
    index = np.arange(sides)
    ring_edges = np.column_stack([index, (index + 1) % sides])
    edges = np.concatenate(
        [ring_edges, ring_edges + sides, np.column_stack([index, index + sides])]
    )
    ring_directions = ring[ring_edges[:, 1]] - ring[ring_edges[:, 0]]
    axis = np.array([[0.0, 0.0, 1.0]])
    directions = np.concatenate([np.column_stack([ring_directions, np.zeros(sides)]), axis])
    side_normals = np.column_stack([ring_directions[:, 1], -ring_directions[:, 0], np.zeros(sides)])
    return _Polytope(vertices, edges, directions, np.concatenate([side_normals, axis]))


def _capsule(subdivisions: int, radius_m: float, half_length_m: float) -> _Polytope:
    """Hull of two ball polytopes at z = -/+ half_length_m: their edges plus each vertex's link."""
    ball = _unit_ball(subdivisions)
    count = len(ball.vertices)
    offset = np.array([0.0, 0.0, half_length_m])
    scaled = ball.vertices * radius_m
    vertices = np.concatenate([scaled - offset, scaled + offset])
    links = np.column_stack([np.arange(count), np.arange(count) + count])
    edges = np.concatenate([ball.edges, ball.edges + count, links])
    return _Polytope(vertices, edges)


def _mesh_polytope(model: mujoco.MjModel, geom: int) -> _Polytope:
    """MuJoCo's convex hull of a mesh (its collision shape), or all vertex pairs without one."""
    vertices = _mesh_vertices(model, geom)
    mesh = int(model.geom_dataid[geom])
    graph_start = int(model.mesh_graphadr[mesh])
    if graph_start >= 0:
        num_vert, num_face = (int(v) for v in model.mesh_graph[graph_start : graph_start + 2])
        face_start = graph_start + 2 + 3 * num_vert + 3 * num_face
        faces = model.mesh_graph[face_start : face_start + 3 * num_face].reshape(-1, 3)
        edges = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
        return _Polytope(vertices, np.unique(np.sort(edges, axis=1), axis=0).astype(np.int64))
    if len(vertices) > _MAX_PAIRWISE_VERTICES:
        raise CostmapError(
            f"mesh geom {_geom_label(model, geom)} has no convex hull and "
            f"{len(vertices)} vertices (at most {_MAX_PAIRWISE_VERTICES} without a hull)"
        )
    first, second = np.triu_indices(len(vertices), k=1)
    return _Polytope(vertices, np.column_stack([first, second]).astype(np.int64))


def _band_sections(
    vertices_w: np.ndarray, edges: np.ndarray, band_lo_m: float, band_hi_m: float
) -> tuple[np.ndarray, np.ndarray]:
    """Points whose hull is each polytope's part inside the band, projected to x, y.

    Args:
        vertices_w: (G, n, 3) world vertices of G polytopes sharing ``edges``.
        edges: (m, 2) their edges.
        band_lo_m: world height of the band's bottom.
        band_hi_m: world height of the band's top.

    Returns:
        points (G, n + 2m, 2) and valid (G, n + 2m) bool: the vertices inside the band, then
        each edge's crossing with the bottom and with the top plane.
    """
    z = vertices_w[:, :, 2]
    points = [vertices_w[:, :, :2]]
    valid = [(z >= band_lo_m) & (z <= band_hi_m)]
    start, end = vertices_w[:, edges[:, 0], :2], vertices_w[:, edges[:, 1], :2]
    z_a, z_b = z[:, edges[:, 0]], z[:, edges[:, 1]]
    for plane_m in (band_lo_m, band_hi_m):
        crossing = (z_a - plane_m) * (z_b - plane_m) < 0
        t = (plane_m - z_a) / np.where(crossing, z_b - z_a, 1.0)
        points.append(start + t[:, :, None] * (end - start))
        valid.append(crossing)
    return np.concatenate(points, axis=1), np.concatenate(valid, axis=1)


def _compacted(points: np.ndarray, valid: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The same footprints with each geom's valid points first and columns no row needs dropped.

    Args:
        points: (G, K, 2) footprint points.
        valid: (G, K) bool.

    Returns:
        points (G, K', 2) and valid (G, K') with K' the largest count of valid points in a row.
    """
    width = int(valid.sum(axis=1).max(initial=0))
    order = np.argsort(~valid, axis=1, kind="stable")[:, :width]
    return np.take_along_axis(points, order[:, :, None], axis=1), np.take_along_axis(
        valid, order, axis=1
    )


def _closed_form_axes(group: _ShapeGroup, rotations: np.ndarray) -> np.ndarray | None:
    """(G, A, 2) unit axes: x, y, every footprint edge normal (zero ones replaced by x); or None.

    A band footprint's edges are projections of the polytope's edges (normal: the perpendicular
    of the projected direction) or cuts of its faces by a band plane (normal: the face normal's
    x, y part).
    """
    if group.edge_directions is None or group.face_normals is None:
        return None
    directions = (rotations @ group.edge_directions.T)[:, :2, :]
    normals = (rotations @ group.face_normals.T)[:, :2, :]
    count = len(rotations)
    axes = np.concatenate(
        [
            np.broadcast_to(np.eye(2), (count, 2, 2)),
            np.stack([-directions[:, 1], directions[:, 0]], axis=1),
            normals,
        ],
        axis=2,
    ).transpose(0, 2, 1)
    return _unit_axes(axes)


def _unit_axes(axes: np.ndarray) -> np.ndarray:
    """(..., 2) axes scaled to unit length; axes too short to have a direction become x."""
    lengths = np.hypot(axes[..., 0], axes[..., 1])
    usable = lengths > 1e-12
    unit = axes / np.where(usable, lengths, 1.0)[..., None]
    unit[~usable] = (1.0, 0.0)
    return unit


def _fill_sections(shape: tuple[int, int], sections: list[_Sections]) -> np.ndarray:
    """(H, W) uint8 grid with 1 in every cell some footprint reaches into.

    Footprint points are (x, y) in cell units from the grid's lower-left corner, so cell
    (row, col) is the square centred at (col + 0.5, row + 0.5). A cell is blocked iff, on every
    separating axis (x, y and the footprint hull's edge normals), the projections of the
    footprint and of the cell square shrunk by ``OVERLAP_TOLERANCE_CELLS`` overlap.
    """
    height, width = shape
    half = 0.5 - OVERLAP_TOLERANCE_CELLS
    if not sections:
        return np.zeros(shape, dtype=np.uint8)
    intervals = []
    for part in sections:
        normals = _hull_axes(part) if part.axes is None else part.axes
        projections = part.points @ normals.transpose(0, 2, 1)
        valid = part.valid[:, :, None]
        pad = half * np.abs(normals).sum(axis=2)
        low = np.where(valid, projections, np.inf).min(axis=1) - pad
        high = np.where(valid, projections, -np.inf).max(axis=1) + pad
        intervals.append(_row_intervals(normals, low, high, shape))
    rows, first, last = (np.concatenate(column) for column in zip(*intervals, strict=True))
    stride = width + 1
    size = height * stride
    steps = np.bincount(rows * stride + first, minlength=size) - np.bincount(
        rows * stride + last + 1, minlength=size
    )
    covered = np.cumsum(steps.reshape(height, stride), axis=1)[:, :width]
    return (covered > 0).astype(np.uint8)


def _hull_axes(part: _Sections) -> np.ndarray:
    """(G, A, 2) unit axes: x, y, then each footprint hull's edge normals, padded with x.

    The hull is found in float32 (centred on a footprint point), so a hull vertex within about
    1e-5 cell of the line through its neighbours may be dropped; the bounds on each axis still
    come from all points, so the test then errs by that much on the blocking side.
    """
    edges_per_geom = []
    for points, valid in zip(part.points, part.valid, strict=True):
        footprint = points[valid]
        local = (footprint - footprint[0]).astype(np.float32)
        hull = footprint[cv2.convexHull(local, returnPoints=False).ravel()]
        edges_per_geom.append(np.roll(hull, -1, axis=0) - hull)
    axes = np.zeros((len(edges_per_geom), 2 + max(map(len, edges_per_geom)), 2))
    axes[:, :, 0] = 1.0
    axes[:, 1] = (0.0, 1.0)
    for axes_of_geom, edges in zip(axes, edges_per_geom, strict=True):
        axes_of_geom[2 : 2 + len(edges), 0] = -edges[:, 1]
        axes_of_geom[2 : 2 + len(edges), 1] = edges[:, 0]
    return _unit_axes(axes)


def _row_intervals(
    normals: np.ndarray, low: np.ndarray, high: np.ndarray, shape: tuple[int, int]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Blocked column runs ``first..last`` on each row, from the separating-axis bounds.

    Args:
        normals: (G, A, 2) unit axes; axis 0 is x and axis 1 is y.
        low: (G, A) least projection a cell centre may have on each axis to be blocked.
        high: (G, A) greatest such projection.
        shape: (H, W) of the grid.

    Returns:
        rows, first, last: (T,) int64 each, one run per row a footprint reaches.
    """
    height, width = shape
    row_lo = np.clip(np.ceil(low[:, 1] - 0.5), 0, height).astype(np.int64)
    row_hi = np.clip(np.floor(high[:, 1] - 0.5), -1, height - 1).astype(np.int64)
    counts = np.maximum(row_hi - row_lo + 1, 0)
    owner = np.repeat(np.arange(len(counts)), counts)
    run_start = np.cumsum(counts) - counts
    rows = row_lo[owner] + np.arange(len(owner)) - run_start[owner]
    center_y = rows + 0.5
    nx, ny = normals[owner, :, 0], normals[owner, :, 1]
    low, high = low[owner], high[owner]
    offset = center_y[:, None] * ny
    slanted = np.abs(nx) > 1e-12
    safe_nx = np.where(slanted, nx, 1.0)
    bound_a, bound_b = (low - offset) / safe_nx, (high - offset) / safe_nx
    x_lo = np.where(slanted, np.minimum(bound_a, bound_b), -np.inf).max(axis=1)
    x_hi = np.where(slanted, np.maximum(bound_a, bound_b), np.inf).min(axis=1)
    row_ok = np.all(slanted | ((offset >= low) & (offset <= high)), axis=1)
    first = np.clip(np.ceil(x_lo - 0.5), 0, width).astype(np.int64)
    last = np.clip(np.floor(x_hi - 0.5), -1, width - 1).astype(np.int64)
    keep = row_ok & (first <= last)
    return rows[keep], first[keep], last[keep]
