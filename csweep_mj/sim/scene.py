"""Composing a house scene with the robot and the cubicle, and the scene's metadata.

Any MJCF file with a floor (a plane geom named ``floor``, or a single unnamed plane), static
geoms, and optionally a body named ``cubicle`` (a child of the worldbody without joints) loads:
:func:`load_scene` parses it with ``mujoco.MjSpec``, makes the cubicle a mocap body (or adds the
project's cubicle when a pose is asked of a scene without one), adds the project's robot at its
start pose, sets the ``implicitfast`` integrator and the project's timestep, compiles, and checks
the layout geometrically.

Conventions a scene file may use:

* ``<site name="robot_start">`` in the worldbody: the robot's default start pose (position and
  yaw of the site).
* Event sources: sites whose name starts with ``event_source``, in the worldbody (fixed) or in the
  cubicle's subtree (they move with it), each with exactly one of
  ``<numeric name="<site>/period_s" data="P"/>`` (an event every ``P`` seconds) or
  ``<numeric name="<site>/rate_per_s" data="R"/>`` (events at ``R`` per second) in ``<custom>``.

Static obstacles are the collision geoms (``contype`` or ``conaffinity`` non-zero) welded to the
world, other than the floor; planes other than the floor are ignored.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple, TypeVar

import mujoco
import numpy as np

from csweep_mj.paths import ASSETS_DIR, SCENES_DIR
from csweep_mj.sim.robot import (
    FLOOR_GEOM,
    ROBOT_BODY,
    RobotConfig,
    RobotError,
    RobotPhysics,
    geom_label,
    yaw_of_quat,
)

ROBOT_XML = ASSETS_DIR / "robot" / "robot.xml"
CUBICLE_XML = ASSETS_DIR / "cubicle" / "cubicle.xml"
CUBICLE_BODY = "cubicle"
CUBICLE_PREFIX = "cubicle/"
ROBOT_START_SITE = "robot_start"
CUBICLE_REGION_SITE = "cubicle_region"
"""A box site, axis-aligned: where a randomised cubicle may stand (``Scene.cubicle_region_m``)."""
EVENT_SOURCE_PREFIX = "event_source"
PERIOD_SUFFIX = "/period_s"
RATE_SUFFIX = "/rate_per_s"
# MuJoCo warns (and appends to MUJOCO_LOG.TXT in the working directory) whenever a spec is
# attached without a name prefix; the robot is attached that way on purpose, so that its names
# (``robot``, ``left_wheel``, ...) stay the ones the rest of the project uses.
_TEAM_STACK_M = 0.5
"""Height between a loaded team's robots before a world places them (the robot is 0.3 m tall)."""
_EMPTY_PREFIX_WARNING = "Attaching a spec with an empty prefix"
_T = TypeVar("_T")


class SceneError(ValueError):
    """A scene file that does not load, or a layout that is not physically sound."""


@dataclass(frozen=True)
class SceneConfig:
    """How a scene is composed and checked."""

    timestep_s: float = 0.005
    """Physics timestep; the robot drives smoothly at 5 ms with ``implicitfast``."""
    overlap_tolerance_m: float = 1e-3
    """Penetration depth above which two geoms count as overlapping (touching is allowed)."""
    robot: RobotConfig = field(default_factory=RobotConfig)
    """Health limits of the robot."""


class Pose2D(NamedTuple):
    """A planar pose: position in metres, yaw in radians (counter-clockwise from +x)."""

    x_m: float
    y_m: float
    yaw_rad: float


@dataclass(frozen=True)
class FloorExtent:
    """The floor's axis-aligned extent in world metres."""

    x_min_m: float
    x_max_m: float
    y_min_m: float
    y_max_m: float

    def contains(self, x_m: float, y_m: float) -> bool:
        """Whether the point ``(x_m, y_m)`` lies on the floor (edges included)."""
        return self.x_min_m <= x_m <= self.x_max_m and self.y_min_m <= y_m <= self.y_max_m

    def describe(self) -> str:
        """The extent as ``x in [a, b] m, y in [c, d] m`` for messages."""
        return (
            f"x in [{self.x_min_m:g}, {self.x_max_m:g}] m, "
            f"y in [{self.y_min_m:g}, {self.y_max_m:g}] m"
        )


@dataclass(frozen=True)
class EventSource:
    """A declared event source, where it is now.

    Attributes:
        name: the site's name (starts with ``event_source``).
        position_m: (x, y, z) world position now.
        on_cubicle: whether the site belongs to the cubicle (it moves with it).
        period_s: seconds between events, for a periodic source; else None.
        rate_per_s: mean events per second, for a random source; else None.
    """

    name: str
    position_m: tuple[float, float, float]
    on_cubicle: bool
    period_s: float | None
    rate_per_s: float | None


@dataclass(frozen=True)
class EventSourceDeclaration:
    """A source as the scene declares it.

    Attributes:
        name: the site's name.
        local_position_m: (x, y, z) in the frame it is attached to: the world's, or the
            cubicle's when ``on_cubicle``.
        on_cubicle: whether the site belongs to the cubicle.
        period_s: seconds between events, or None.
        rate_per_s: mean events per second, or None.
    """

    name: str
    local_position_m: tuple[float, float, float]
    on_cubicle: bool
    period_s: float | None
    rate_per_s: float | None


@dataclass(frozen=True, eq=False)
class Scene:
    """A compiled scene: the model and its state, and what the loader learnt about it.

    Attributes:
        path: the scene file.
        model: the compiled model (house, cubicle, robot).
        data: its state; the robot stands at its start pose.
        robot: named access to the robot.
        floor_extent_m: the floor's extent (the floor plane's size when finite, else the
            bounding box of the static geoms).
        static_geom_ids: (n,) int64, ids of the static obstacle geoms.
        cubicle_body_id: id of the mocap body ``cubicle``, or None when the scene has none.
        cubicle_geom_ids: (k,) int64, ids of the cubicle's collision geoms (empty without one).
        cubicle_added: whether the loader added the project's cubicle (the file had none).
        config: the configuration it was composed with.
        source_declarations: the event sources the file declares, in site order.
        mjcf_xml: the composed model as one self-contained MJCF document (for recordings).
        cubicle_region_m: where a randomised cubicle may stand (its whole footprint inside):
            the box site ``cubicle_region`` when the file declares one, else the floor.
    """

    path: Path
    model: mujoco.MjModel
    data: mujoco.MjData
    robot: RobotPhysics
    floor_extent_m: FloorExtent
    static_geom_ids: np.ndarray
    cubicle_body_id: int | None
    cubicle_geom_ids: np.ndarray
    cubicle_added: bool
    config: SceneConfig
    source_declarations: tuple[EventSourceDeclaration, ...]
    mjcf_xml: str = ""
    cubicle_region_m: FloorExtent | None = None
    team_robots: tuple[RobotPhysics, ...] = ()
    """The other robots of a team (``load_scene(robots=N)``), robot 1 first."""

    @property
    def robots(self) -> tuple[RobotPhysics, ...]:
        """Every robot, ``robot`` first (one robot unless loaded with ``robots=N``)."""
        return (self.robot, *self.team_robots)


def scene_files() -> list[Path]:
    """The shipped scene files (``assets/scenes/*.xml``), sorted by name."""
    return sorted(SCENES_DIR.glob("*.xml"))


@contextmanager
def _mujoco_warnings_collected() -> Iterator[None]:
    """Collect MuJoCo's C-level warnings (instead of printing them and appending them to
    ``MUJOCO_LOG.TXT`` in the working folder); on success re-issue each distinct one, but the
    robot's empty attach prefix, through Python's ``warnings``; on failure drop them (the
    error says what failed, in one line)."""
    collected: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(collected.append)
    try:
        with warnings.catch_warnings():
            warnings.filterwarnings("ignore", message=_EMPTY_PREFIX_WARNING)
            yield
    finally:
        mujoco.set_mju_user_warning(previous)
    for message in dict.fromkeys(collected):
        if not message.startswith(_EMPTY_PREFIX_WARNING):
            warnings.warn(f"MuJoCo: {message}", RuntimeWarning, stacklevel=3)


@_mujoco_warnings_collected()
def load_scene(
    path: str | Path,
    *,
    cubicle_pose: Pose2D | tuple[float, float, float] | None = None,
    start_xy_m: tuple[float, float] | None = None,
    start_yaw_rad: float | None = None,
    config: SceneConfig | None = None,
    robots: int = 1,
) -> Scene:
    """Load a house MJCF, add the robot and place the cubicle, compile and check it.

    Args:
        path: the scene (or bare house) MJCF file.
        cubicle_pose: ``(x_m, y_m, yaw_rad)`` for the scene's ``cubicle`` body, or for the
            project's cubicle added when the scene has none; None keeps the file's cubicle where
            it is (and adds none).
        start_xy_m: the robot's start position; None takes the ``robot_start`` site, else the
            free spot (clear of obstacles by the costmap's inflation radius) nearest the centre
            of the floor.
        start_yaw_rad: the robot's start heading; None takes the ``robot_start`` site's yaw when
            the position comes from that site, else 0.
        config: composition settings; the defaults when None.
        robots: robots to add (beyond the paper: a team). The first is the one above; robot
            ``k >= 1`` is named with the prefix ``robot_prefix(k)`` and waits ``k`` times
            ``_TEAM_STACK_M`` above the first's start, touching nothing, until a team world
            places them all on the floor (``csweep_mj.sim.team_house``). One robot
            gives the scene it always gave, byte for byte.

    Returns:
        The compiled scene, with ``mj_forward`` run on its state.

    Raises:
        SceneError: the file does not parse or compile (MuJoCo's message is passed on), it has
            no floor or already a robot, a body has a joint, the cubicle is nested or jointed,
            lies outside the floor or overlaps a static geom or the robot, the robot's start is
            off the floor or overlaps something, or an event source is malformed.
    """
    config = config or SceneConfig()
    if not config.timestep_s > 0:
        raise SceneError(f"timestep must be positive, got {config.timestep_s} s")
    path = Path(path)
    if robots < 1:
        raise SceneError(f"a scene needs at least 1 robot, got {robots}")
    if not path.is_file():
        raise SceneError(f"scene file not found: {path}")
    spec = _mujoco_call(path, "does not parse", lambda: mujoco.MjSpec.from_file(str(path)))
    if spec.body(ROBOT_BODY) is not None:
        raise SceneError(f"{path.name}: already has a body named {ROBOT_BODY!r}")
    _name_floor(spec, path)
    spec.option.timestep = config.timestep_s
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    cubicle_added = _prepare_cubicle(spec, path, wanted=cubicle_pose is not None)

    bare_model = _mujoco_call(path, "does not compile", spec.compile)
    if bare_model.njnt > 0:
        name = mujoco.mj_id2name(bare_model, mujoco.mjtObj.mjOBJ_JOINT, 0) or "0"
        body = mujoco.mj_id2name(bare_model, mujoco.mjtObj.mjOBJ_BODY, bare_model.jnt_bodyid[0])
        raise SceneError(
            f"{path.name}: joint {name!r} lets body {body!r} move; a scene is static (only the "
            "robot, added by csweep_mj, and the cubicle move)"
        )
    bare_data = mujoco.MjData(bare_model)
    mujoco.mj_kinematics(bare_model, bare_data)
    floor_id = mujoco.mj_name2id(bare_model, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM)
    extent = _floor_extent(bare_model, bare_data, floor_id, path)
    start = _start_pose(bare_model, bare_data, start_xy_m, start_yaw_rad, extent)
    if not extent.contains(start.x_m, start.y_m):
        raise SceneError(
            f"{path.name}: robot start ({start.x_m:g}, {start.y_m:g}) is off the floor "
            f"({extent.describe()})"
        )

    floor_z_m = float(bare_model.geom_pos[floor_id, 2])
    for k in range(robots):  # a team's others stacked above the first, touching nothing
        _attach_robot(spec, start, floor_z_m + k * _TEAM_STACK_M, robot_prefix(k))
    model = _mujoco_call(path, "does not compile with the robot", spec.compile)
    mjcf_xml = spec.to_xml()
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    cubicle_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_BODY, CUBICLE_BODY)
    scene = Scene(
        path=path,
        model=model,
        data=data,
        robot=RobotPhysics(model, config.robot),
        floor_extent_m=extent,
        static_geom_ids=_static_geom_ids(model),
        cubicle_body_id=None if cubicle_id < 0 else int(cubicle_id),
        cubicle_geom_ids=_collision_subtree_geoms(model, cubicle_id),
        cubicle_added=cubicle_added,
        config=config,
        source_declarations=_source_declarations(model, data, cubicle_id, path),
        mjcf_xml=mjcf_xml,
        cubicle_region_m=_cubicle_region(model, data, path) or extent,
        team_robots=tuple(
            RobotPhysics(model, config.robot, robot_prefix(k)) for k in range(1, robots)
        ),
    )
    _check_robot_start(scene, start)
    if scene.cubicle_body_id is not None:
        if scene.cubicle_geom_ids.size == 0:
            raise SceneError(f"{path.name}: body {CUBICLE_BODY!r} has no collision geom")
        if cubicle_pose is None:
            problem = _cubicle_problem(scene)
            if problem is not None:
                raise SceneError(f"{path.name}: the cubicle {problem}")
        else:
            set_cubicle_pose(scene, cubicle_pose)
    mujoco.mj_forward(model, data)
    return scene


def cubicle_pose(scene: Scene) -> Pose2D | None:
    """The cubicle's planar pose now, or None when the scene has no cubicle."""
    if scene.cubicle_body_id is None:
        return None
    mocap_id = scene.model.body_mocapid[scene.cubicle_body_id]
    x_m, y_m = scene.data.mocap_pos[mocap_id, :2]
    return Pose2D(float(x_m), float(y_m), yaw_of_quat(scene.data.mocap_quat[mocap_id]))


def set_cubicle_pose(
    scene: Scene, pose: Pose2D | tuple[float, float, float], *, ignore_robot: bool = False
) -> None:
    """Move the cubicle (and the sources on it) to ``pose``, keeping it there across resets.

    The new pose is checked first: on failure the cubicle stays where it was.

    Args:
        scene: a scene with a cubicle.
        pose: ``(x_m, y_m, yaw_rad)`` of the cubicle's origin (the centre of its footprint).
        ignore_robot: do not check the cubicle against the robot's body (a world that places
            its robot after the cubicle, away from it: ``csweep_mj.sim.house_model``).

    Raises:
        SceneError: the scene has no cubicle, or at ``pose`` the cubicle would lie outside the
            floor or overlap a static geom or the robot.
    """
    if scene.cubicle_body_id is None:
        raise SceneError(f"{scene.path.name}: has no cubicle to move")
    if len(pose) != 3 or not all(math.isfinite(float(v)) for v in pose):
        raise SceneError(
            f"cubicle pose must be three finite numbers (x_m, y_m, yaw_rad), got {pose}"
        )
    pose = Pose2D(*(float(v) for v in pose))
    model, data = scene.model, scene.data
    mocap_id = model.body_mocapid[scene.cubicle_body_id]
    old_pos = data.mocap_pos[mocap_id].copy()
    old_quat = data.mocap_quat[mocap_id].copy()
    data.mocap_pos[mocap_id] = [pose.x_m, pose.y_m, old_pos[2]]
    data.mocap_quat[mocap_id] = _quat_of_yaw(pose.yaw_rad)
    mujoco.mj_kinematics(model, data)
    problem = _cubicle_problem(scene, ignore_robot=ignore_robot)
    if problem is not None:
        data.mocap_pos[mocap_id] = old_pos
        data.mocap_quat[mocap_id] = old_quat
        mujoco.mj_kinematics(model, data)
        raise SceneError(
            f"cubicle at ({pose.x_m:g}, {pose.y_m:g}, yaw {pose.yaw_rad:g} rad) {problem}"
        )
    # mj_resetData restores mocap bodies from body_pos / body_quat: keep the new pose there too.
    model.body_pos[scene.cubicle_body_id] = data.mocap_pos[mocap_id]
    model.body_quat[scene.cubicle_body_id] = data.mocap_quat[mocap_id]


def static_geom_at(scene: Scene, point_m: Sequence[float]) -> str | None:
    """The static geom (welded to the world: a wall, a shelf; not the cubicle, not the floor)
    whose bounding box, in its own frame, holds ``point_m`` (x, y, z); None when there is none.

    A box's bounding box is the box; other shapes count their box (a conservative test).
    """
    model, data = scene.model, scene.data
    point = np.asarray(point_m, dtype=float)
    for geom in range(model.ngeom):
        static = model.body_weldid[model.geom_bodyid[geom]] == 0
        if not static or model.geom_type[geom] == mujoco.mjtGeom.mjGEOM_PLANE:
            continue
        centre, half = model.geom_aabb[geom, :3], model.geom_aabb[geom, 3:]
        local = data.geom_xmat[geom].reshape(3, 3).T @ (point - data.geom_xpos[geom]) - centre
        if (np.abs(local) < half).all():
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, geom)
            return name or f"#{geom}"
    return None


def event_sources(scene: Scene) -> list[EventSource]:
    """The scene's declared event sources with their world positions now (empty if none)."""
    sources = []
    for source in scene.source_declarations:
        world = np.asarray(source.local_position_m)
        if source.on_cubicle and scene.cubicle_body_id is not None:
            mocap_id = scene.model.body_mocapid[scene.cubicle_body_id]
            rot = _rotation_of_quat(scene.data.mocap_quat[mocap_id])
            world = scene.data.mocap_pos[mocap_id] + rot @ world
        sources.append(
            EventSource(
                name=source.name,
                position_m=(float(world[0]), float(world[1]), float(world[2])),
                on_cubicle=source.on_cubicle,
                period_s=source.period_s,
                rate_per_s=source.rate_per_s,
            )
        )
    return sources


def reset_scene(scene: Scene) -> None:
    """Put the robot back at its start pose, at rest, time 0 (the cubicle stays where it is)."""
    mujoco.mj_resetData(scene.model, scene.data)
    mujoco.mj_forward(scene.model, scene.data)


def check_robot(scene: Scene, robot: RobotPhysics | None = None) -> None:
    """Raise if the robot (``scene.robot`` when None) has fallen over or left the floor.

    Raises:
        RobotError: the robot tilts past ``max_tilt_deg``, its base is outside the height band
            around the floor, or it is beyond the floor's extent.
    """
    robot = robot or scene.robot
    data, limits = scene.data, robot.config
    name = f"robot {robot.prefix.rstrip('/')}" if robot.prefix else "robot"
    if not robot.is_upright(data):
        raise RobotError(
            f"{name} fell over at t={data.time:.2f} s: tilted {robot.tilt_deg(data):.1f} deg "
            f"(limit {limits.max_tilt_deg:g} deg)"
        )
    if not robot.is_on_floor(data):
        raise RobotError(
            f"{name} left the floor at t={data.time:.2f} s: its base is "
            f"{robot.base_height_m(data):+.3f} m from the floor (allowed "
            f"-{limits.max_depth_below_floor_m:g} to +{limits.max_height_above_floor_m:g} m)"
        )
    x_m, y_m, _ = robot.pose(data)
    if not scene.floor_extent_m.contains(x_m, y_m):
        raise RobotError(
            f"{name} left the floor at t={data.time:.2f} s: at ({x_m:.2f}, {y_m:.2f}), outside "
            f"{scene.floor_extent_m.describe()}"
        )


def _one_line(message: str) -> str:
    """MuJoCo's multi-line message joined into one line."""
    return "; ".join(line.strip() for line in message.splitlines() if line.strip())


def _mujoco_call(path: Path, failure: str, call: Callable[[], _T]) -> _T:
    """Run a MuJoCo parse or compile, turning its ValueError into a one-line SceneError."""
    try:
        return call()
    except ValueError as error:
        raise SceneError(f"{path.name}: {failure}: {_one_line(str(error))}") from error


def _name_floor(spec: mujoco.MjSpec, path: Path) -> None:
    """Make sure a geom is named ``floor``: name the scene's single unnamed plane, if need be."""
    if spec.geom(FLOOR_GEOM) is not None:
        if spec.geom(FLOOR_GEOM).type != mujoco.mjtGeom.mjGEOM_PLANE:
            raise SceneError(f"{path.name}: geom {FLOOR_GEOM!r} must be a plane")
        return
    planes = [geom for geom in spec.geoms if geom.type == mujoco.mjtGeom.mjGEOM_PLANE]
    if len(planes) != 1 or planes[0].name:
        raise SceneError(
            f"{path.name}: has no floor (a plane geom named {FLOOR_GEOM!r}, "
            "or a single unnamed plane)"
        )
    planes[0].name = FLOOR_GEOM


def _prepare_cubicle(spec: mujoco.MjSpec, path: Path, *, wanted: bool) -> bool:
    """Make the scene's cubicle a mocap body, or add the project's one when wanted.

    Returns:
        Whether the project's cubicle was added.
    """
    body = spec.body(CUBICLE_BODY)
    if body is not None:
        if body.parent.name != spec.worldbody.name:
            raise SceneError(f"{path.name}: body {CUBICLE_BODY!r} must be a child of the worldbody")
        if len(body.joints) > 0:
            raise SceneError(f"{path.name}: body {CUBICLE_BODY!r} must have no joints")
        body.mocap = True
        return False
    if not wanted:
        return False
    cubicle_spec = mujoco.MjSpec.from_file(str(CUBICLE_XML))
    floor_z_m = float(spec.geom(FLOOR_GEOM).pos[2])
    body = spec.worldbody.add_body(name=CUBICLE_BODY, mocap=True, pos=[0.0, 0.0, floor_z_m])
    body.add_frame().attach_body(cubicle_spec.body(CUBICLE_BODY), CUBICLE_PREFIX, "")
    return True


def robot_prefix(k: int) -> str:
    """The name prefix of a team's robot ``k``: none for the first, ``robot<k>/`` after it."""
    return "" if k == 0 else f"robot{k}/"


def _attach_robot(spec: mujoco.MjSpec, start: Pose2D, floor_z_m: float, prefix: str) -> None:
    """Attach the project's robot to the worldbody at ``start``, standing on the floor, its names
    prefixed with ``prefix``."""
    robot_spec = mujoco.MjSpec.from_file(str(ROBOT_XML))
    frame = spec.worldbody.add_frame(
        pos=[start.x_m, start.y_m, floor_z_m], quat=_quat_of_yaw(start.yaw_rad)
    )
    frame.attach_body(robot_spec.body(ROBOT_BODY), prefix, "")


def _start_pose(
    model: mujoco.MjModel,
    data: mujoco.MjData,
    start_xy_m: tuple[float, float] | None,
    start_yaw_rad: float | None,
    extent: FloorExtent,
) -> Pose2D:
    """The robot's start: the arguments, else the ``robot_start`` site, else the floor's centre."""
    if start_xy_m is not None:
        return Pose2D(float(start_xy_m[0]), float(start_xy_m[1]), float(start_yaw_rad or 0.0))
    site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, ROBOT_START_SITE)
    if site_id >= 0:
        x_m, y_m = data.site_xpos[site_id, :2]
        site_yaw = math.atan2(data.site_xmat[site_id, 3], data.site_xmat[site_id, 0])
        yaw = site_yaw if start_yaw_rad is None else start_yaw_rad
        return Pose2D(float(x_m), float(y_m), float(yaw))
    x_m, y_m = _free_spot_near_centre(model, data, extent)
    return Pose2D(x_m, y_m, float(start_yaw_rad or 0.0))


def _cubicle_region(model: mujoco.MjModel, data: mujoco.MjData, path: Path) -> FloorExtent | None:
    """The ``cubicle_region`` box site's extent on the floor, or None when there is none.

    Raises:
        SceneError: the site is not a box, or is turned about the vertical.
    """
    site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, CUBICLE_REGION_SITE)
    if site_id < 0:
        return None
    if model.site_type[site_id] != mujoco.mjtGeom.mjGEOM_BOX:
        raise SceneError(f"{path.name}: site {CUBICLE_REGION_SITE!r} must be a box")
    xmat = data.site_xmat[site_id].reshape(3, 3)
    if not np.allclose(np.abs(xmat[:2, :2]), np.eye(2), atol=1e-6):
        raise SceneError(f"{path.name}: site {CUBICLE_REGION_SITE!r} must be axis-aligned")
    (x_m, y_m), (half_x, half_y) = data.site_xpos[site_id, :2], model.site_size[site_id, :2]
    return FloorExtent(
        float(x_m - half_x), float(x_m + half_x), float(y_m - half_y), float(y_m + half_y)
    )


def _free_spot_near_centre(
    model: mujoco.MjModel, data: mujoco.MjData, extent: FloorExtent
) -> tuple[float, float]:
    """The free costmap cell (inflated for the robot) nearest the floor's centre, in metres."""
    from csweep_mj.sim.costmap import CostmapRasterizer

    costmap = CostmapRasterizer(model, data).rasterize(data)
    free_rows, free_cols = np.nonzero(~costmap.inflated())
    centre_x = 0.5 * (extent.x_min_m + extent.x_max_m)
    centre_y = 0.5 * (extent.y_min_m + extent.y_max_m)
    if free_rows.size == 0:
        return centre_x, centre_y
    res = costmap.resolution_m
    xs = costmap.origin_xy_m[0] + (free_cols + 0.5) * res
    ys = costmap.origin_xy_m[1] + (free_rows + 0.5) * res
    k = int(np.argmin((xs - centre_x) ** 2 + (ys - centre_y) ** 2))
    return float(xs[k]), float(ys[k])


def _world_aabbs(
    model: mujoco.MjModel, data: mujoco.MjData, geom_ids: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World-axis-aligned bounding boxes of geoms: ``(lo, hi)``, each (n, 3) metres."""
    rot = data.geom_xmat[geom_ids].reshape(-1, 3, 3)
    centre = data.geom_xpos[geom_ids] + np.einsum("nij,nj->ni", rot, model.geom_aabb[geom_ids, :3])
    half = np.einsum("nij,nj->ni", np.abs(rot), model.geom_aabb[geom_ids, 3:])
    return centre - half, centre + half


def _floor_extent(
    model: mujoco.MjModel, data: mujoco.MjData, floor_id: int, path: Path
) -> FloorExtent:
    """The finite floor plane's rectangle, else the bounding box of the static geoms."""
    up = data.geom_xmat[floor_id].reshape(3, 3)[:, 2]
    if up[2] < 1.0 - 1e-9:
        raise SceneError(f"{path.name}: the floor must be horizontal")
    half_x, half_y = model.geom_size[floor_id, :2]
    if half_x > 0 and half_y > 0:
        rot = data.geom_xmat[floor_id].reshape(3, 3)[:2, :2]
        half = np.abs(rot) @ np.array([half_x, half_y])
        centre = data.geom_xpos[floor_id, :2]
        lo, hi = centre - half, centre + half
    else:
        static = _static_geom_ids(model)
        if static.size == 0:
            raise SceneError(f"{path.name}: the floor is infinite and there are no static geoms")
        lo3, hi3 = _world_aabbs(model, data, static)
        lo, hi = lo3.min(axis=0)[:2], hi3.max(axis=0)[:2]
    return FloorExtent(float(lo[0]), float(hi[0]), float(lo[1]), float(hi[1]))


def _is_collision_geom(model: mujoco.MjModel) -> np.ndarray:
    """(ngeom,) bool: geoms that take part in contacts."""
    return (model.geom_contype != 0) | (model.geom_conaffinity != 0)


def _static_geom_ids(model: mujoco.MjModel) -> np.ndarray:
    """Ids of the collision geoms welded to the world, except planes (the floor among them)."""
    welded = model.body_weldid[model.geom_bodyid] == 0
    not_plane = model.geom_type != int(mujoco.mjtGeom.mjGEOM_PLANE)
    return np.flatnonzero(welded & not_plane & _is_collision_geom(model))


def _collision_subtree_geoms(model: mujoco.MjModel, root_body_id: int) -> np.ndarray:
    """Ids of the collision geoms in the subtree of a child of the world (empty for -1)."""
    if root_body_id < 0:
        return np.zeros(0, dtype=np.int64)
    in_subtree = model.body_rootid[model.geom_bodyid] == root_body_id
    return np.flatnonzero(in_subtree & _is_collision_geom(model))


def _first_overlap(scene: Scene, geoms_a: np.ndarray, geoms_b: np.ndarray) -> int | None:
    """The first geom of ``geoms_b`` that penetrates a geom of ``geoms_a``, or None."""
    if geoms_a.size == 0 or geoms_b.size == 0:
        return None
    model, data = scene.model, scene.data
    tol = scene.config.overlap_tolerance_m
    lo_a, hi_a = _world_aabbs(model, data, geoms_a)
    lo_b, hi_b = _world_aabbs(model, data, geoms_b)
    boxes_meet = np.all(
        (lo_a[:, None, :] < hi_b[None, :, :] - tol) & (lo_b[None, :, :] < hi_a[:, None, :] - tol),
        axis=2,
    )
    for i, j in zip(*np.nonzero(boxes_meet), strict=True):
        if mujoco.mj_geomDistance(model, data, int(geoms_a[i]), int(geoms_b[j]), 0.0, None) < -tol:
            return int(geoms_b[j])
    return None


def _cubicle_problem(scene: Scene, *, ignore_robot: bool = False) -> str | None:
    """Why the cubicle cannot stand where it is now (kinematics up to date), or None."""
    extent, tol = scene.floor_extent_m, scene.config.overlap_tolerance_m
    lo, hi = _world_aabbs(scene.model, scene.data, scene.cubicle_geom_ids)
    if (
        lo[:, 0].min() < extent.x_min_m - tol
        or hi[:, 0].max() > extent.x_max_m + tol
        or lo[:, 1].min() < extent.y_min_m - tol
        or hi[:, 1].max() > extent.y_max_m + tol
    ):
        return f"lies (partly) outside the floor ({extent.describe()})"
    wall = _first_overlap(scene, scene.cubicle_geom_ids, scene.static_geom_ids)
    if wall is not None:
        return f"overlaps the static geom {geom_label(scene.model, wall)!r}"
    robot = _robot_collision_geoms(scene)
    if not ignore_robot and _first_overlap(scene, scene.cubicle_geom_ids, robot) is not None:
        return "overlaps the robot"
    return None


def _robot_collision_geoms(scene: Scene) -> np.ndarray:
    """Ids of the robot's collision geoms."""
    return scene.robot.geom_ids[_is_collision_geom(scene.model)[scene.robot.geom_ids]]


def _check_robot_start(scene: Scene, start: Pose2D) -> None:
    """Raise if the robot at its start pose penetrates a static geom."""
    hit = _first_overlap(scene, _robot_collision_geoms(scene), scene.static_geom_ids)
    if hit is not None:
        raise SceneError(
            f"{scene.path.name}: robot start ({start.x_m:g}, {start.y_m:g}) overlaps the static "
            f"geom {geom_label(scene.model, hit)!r}"
        )


def _source_declarations(
    model: mujoco.MjModel, data: mujoco.MjData, cubicle_id: int, path: Path
) -> tuple[EventSourceDeclaration, ...]:
    """Parse the ``event_source*`` sites and their period / rate numerics."""
    numerics = {
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_NUMERIC, i): i for i in range(model.nnumeric)
    }
    declared = []
    for site_id in range(model.nsite):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, site_id) or ""
        if not name.startswith(EVENT_SOURCE_PREFIX):
            continue
        body_id = int(model.site_bodyid[site_id])
        on_cubicle = cubicle_id >= 0 and model.body_rootid[body_id] == cubicle_id
        if body_id != 0 and not on_cubicle:
            raise SceneError(
                f"{path.name}: event source {name!r} must be in the worldbody or the cubicle"
            )
        period_s = _positive_numeric(model, numerics.pop(name + PERIOD_SUFFIX, None), path)
        rate_per_s = _positive_numeric(model, numerics.pop(name + RATE_SUFFIX, None), path)
        if period_s is not None and (period_s < 1 or period_s != round(period_s)):
            raise SceneError(
                f"{path.name}: numeric '{name}{PERIOD_SUFFIX}' must be a whole number of seconds "
                f"(events fall on the clock's seconds), got {period_s:g}"
            )
        if (period_s is None) == (rate_per_s is None):
            raise SceneError(
                f"{path.name}: event source {name!r} needs exactly one of the numerics "
                f"'{name}{PERIOD_SUFFIX}' and '{name}{RATE_SUFFIX}'"
            )
        position = data.site_xpos[site_id]
        if on_cubicle:
            rot = data.xmat[cubicle_id].reshape(3, 3)
            position = rot.T @ (position - data.xpos[cubicle_id])
        declared.append(
            EventSourceDeclaration(
                name=name,
                local_position_m=(float(position[0]), float(position[1]), float(position[2])),
                on_cubicle=bool(on_cubicle),
                period_s=period_s,
                rate_per_s=rate_per_s,
            )
        )
    strays = sorted(name for name in numerics if name.startswith(EVENT_SOURCE_PREFIX))
    if strays:
        raise SceneError(f"{path.name}: numeric {strays[0]!r} names no event_source site")
    return tuple(declared)


def _positive_numeric(model: mujoco.MjModel, numeric_id: int | None, path: Path) -> float | None:
    """The single positive value of a numeric, None for a missing one."""
    if numeric_id is None:
        return None
    start, size = model.numeric_adr[numeric_id], model.numeric_size[numeric_id]
    values = model.numeric_data[start : start + size]
    name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_NUMERIC, numeric_id)
    if size != 1 or not math.isfinite(values[0]) or values[0] <= 0:
        raise SceneError(f"{path.name}: numeric {name!r} must hold one positive number")
    return float(values[0])


def _quat_of_yaw(yaw_rad: float) -> np.ndarray:
    """(4,) float64 unit quaternion (w, x, y, z) of a rotation by ``yaw_rad`` about +z."""
    return np.array([math.cos(0.5 * yaw_rad), 0.0, 0.0, math.sin(0.5 * yaw_rad)])


def _rotation_of_quat(quat: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix of a quaternion (w, x, y, z)."""
    mat = np.zeros(9)
    mujoco.mju_quat2Mat(mat, np.asarray(quat, dtype=np.float64))
    return mat.reshape(3, 3)
