"""The MuJoCo house as a continual-area-sweeping Semi-MDP (the paper's section V-C, in MuJoCo).

Same world interface as the gridworld (``csweep_mj.core.world``), on the house's costmap grid
(300 x 300 cells of 0.1 m for the shipped 30 m house).
"""

from __future__ import annotations

import hashlib
import math
from dataclasses import dataclass, field, replace
from typing import Any, Protocol

import cv2
import mujoco
import numpy as np
from gymnasium import spaces

from csweep_mj.core.events import EventField, EventKind, EventLocation, EventSpec, draw_locations
from csweep_mj.core.sweep_env import TIME_EPS_S, SweepEnv
from csweep_mj.sim.actuator_noise import ActuatorNoise
from csweep_mj.sim.costmap import Costmap, CostmapConfig, CostmapRasterizer
from csweep_mj.sim.planner import NoPathError, astar, distance_field_m, smooth_path
from csweep_mj.sim.pure_pursuit import PursuitConfig, PursuitStatus, pursuit_step
from csweep_mj.sim.robot import RobotPhysics
from csweep_mj.sim.scene import (
    Pose2D,
    Scene,
    check_robot,
    event_sources,
    set_cubicle_pose,
    static_geom_at,
)

FURNITURE_CHANNEL = 3
"""The observation channel of the cubicle's cells (``HouseConfig.furniture_channel``)."""


class RunObserver(Protocol):
    """What a recording needs to hear from a house run (all times in simulated seconds)."""

    def on_reset(self, world: HouseWorld) -> None:
        """A run starts (costmap, scene and sources are final for it)."""
        ...

    def on_tick(self, t_s: float, pose: tuple[float, float, float], robot: int = 0) -> None:
        """The robot (robot ``robot`` of a team) is at ``pose`` after a control period."""
        ...

    def on_decision(
        self,
        t_s: float,
        goal_cell: int,
        goal_xy_m: tuple[float, float],
        plan_xy_m: np.ndarray | None,
        robot: int = 0,
    ) -> None:
        """A goal was chosen for the robot (robot ``robot`` of a team), and planned, unless
        the robot waits."""
        ...

    def on_detection(self, t_s: float, source: int, occurred_s: float) -> None:
        """An event of source ``source`` that occurred at ``occurred_s`` was detected."""
        ...

    def on_step(self, world: HouseWorld, info: dict[str, Any]) -> None:
        """A decision ended."""
        ...


class HouseError(ValueError):
    """A request the house cannot carry out (a start off the free space, an unknown source)."""


def sight_disk(radius_cells: float) -> np.ndarray:
    """(2r + 1, 2r + 1) bool, ``r = floor(radius_cells)``: the cells within the radius of the
    centre cell (centre to centre), the footprint of one sighting."""
    r = math.floor(radius_cells)
    dy, dx = np.mgrid[-r : r + 1, -r : r + 1]
    return (dx * dx + dy * dy) <= radius_cells * radius_cells


def mark_seen(last_seen_s: np.ndarray, cell: int, t_s: float, disk: np.ndarray) -> None:
    """Marks a sighting: ``t_s`` on the disc ``disk`` (``sight_disk``) centred on ``cell``.

    The house marks every sighting with this, so a grid of last-seen times rebuilt from the
    infos' ``sight_cells`` and ``sight_times_s`` is the house's own.

    Args:
        last_seen_s: (H, W) last-seen times, changed in place (clipped at its edges).
        cell: flat index of the disc's centre.
        t_s: the sighting's time.
        disk: (2r + 1, 2r + 1) bool footprint.
    """
    height, width = last_seen_s.shape
    row, col = divmod(int(cell), width)
    r = disk.shape[0] // 2
    r0, r1 = max(row - r, 0), min(row + r + 1, height)
    c0, c1 = max(col - r, 0), min(col + r + 1, width)
    last_seen_s[r0:r1, c0:c1][disk[r0 - row + r : r1 - row + r, c0 - col + r : c1 - col + r]] = t_s


@dataclass(frozen=True)
class HouseConfig:
    """Settings of the house world.

    Attributes:
        alpha_per_s: rate in the ``exp(-alpha * t_d)`` channel (house sources fire every 10-60 s).
        detection_radius_m: a pending event is detected when the robot's base passes this close.
        control_period_s: pure pursuit runs at this period (10 Hz, as a ROS controller would).
        stall_window_s: a drive fails when the robot gains less than ``stall_progress_m`` of
            path progress over this long.
        stall_progress_m: see ``stall_window_s``.
        timeout_factor: a drive fails after this many times its nominal duration ...
        timeout_margin_s: ... plus this margin.
        wheel_speed_noise: relative standard deviation of each wheel's speed about its command
            (0: exact wheels); see ``csweep_mj.sim.actuator_noise``.
        wheel_noise_correlation_s: correlation time of the wheel-speed error (``inf``: one
            constant error per wheel and drive).
        stop_midway_prob: chance per drive that the robot stops at a uniformly drawn fraction of
            its path (status ``"stopped"``, counted in ``failures``).
        bound: most pending events per source (the paper's realistic setting: 1).
        drawn_events: event kind drawn per seed on free cells when the scene declares no source.
        furniture_channel: beyond the paper, a fourth observation channel (``FURNITURE_CHANNEL``)
            marking the movable cubicle's cells, 1 where it blocks, as a semantic map that tells
            furniture from walls would (the paper's state has the costmap only).
        wait_action: the robot's own cell is a valid goal, a one-second wait (the paper's
            action set: any free cell). False (beyond the paper) leaves it out, so every
            decision drives: a wait's target bootstraps from its own state one second older,
            where an overestimate feeds itself, and a greedy policy can wait out of every
            source's sight for ever.
        costmap: costmap settings (resolution, height band, inflation).
        pursuit: controller settings (the wheel geometry is replaced by the robot's own).
    """

    alpha_per_s: float = 0.02
    detection_radius_m: float = 2.0
    control_period_s: float = 0.1
    stall_window_s: float = 8.0
    stall_progress_m: float = 0.2
    timeout_factor: float = 3.0
    timeout_margin_s: float = 20.0
    wheel_speed_noise: float = 0.0
    wheel_noise_correlation_s: float = 2.0
    stop_midway_prob: float = 0.0
    bound: int | None = 1
    drawn_events: str = "periodic"
    wait_action: bool = True
    furniture_channel: bool = False
    costmap: CostmapConfig = field(default_factory=CostmapConfig)
    pursuit: PursuitConfig = field(default_factory=PursuitConfig)

    def __post_init__(self) -> None:
        for name in ("wheel_speed_noise", "stop_midway_prob"):
            value = getattr(self, name)
            if not (math.isfinite(value) and 0 <= value <= 1):
                raise HouseError(f"HouseConfig.{name} must be in [0, 1], got {value!r}")
        if not self.wheel_noise_correlation_s > 0:
            raise HouseError(
                "HouseConfig.wheel_noise_correlation_s must be positive, got "
                f"{self.wheel_noise_correlation_s!r}"
            )

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> HouseConfig:
        """The settings from ``dataclasses.asdict`` of one (as a data file's metadata holds them).

        Raises:
            HouseError: a name that is not a setting.
        """
        try:
            nested = {
                "costmap": CostmapConfig(**values.get("costmap", {})),
                "pursuit": PursuitConfig(**values.get("pursuit", {})),
            }
            return cls(**{**values, **nested})
        except TypeError as error:
            raise HouseError(f"not house settings: {error}") from None

    @property
    def actuator_noise(self) -> bool:
        """Whether drives are noisy (wheel speeds or stops midway)."""
        return self.wheel_speed_noise > 0 or self.stop_midway_prob > 0


FAILED_DRIVES = ("timeout", "stalled", "stopped")
"""The statuses of a drive that counts in ``failures``."""


class Drive:
    """One drive along (m, 2) waypoints with regulated pure pursuit, a control tick at a time.

    The drive loop's state (path progress, the stall check, the time-out, a stop midway), so
    that one robot's loop (``HouseWorld._follow``) and a team's, where every robot drives in the
    same ticks, run the same rule. Per tick: ``command`` before the physics, ``after_tick``
    after it.

    Args:
        world: the house (its settings, clock and clearance field).
        robot: the robot that drives.
        waypoints: (m, 2) the path in metres, from the robot.
        noise: the robot's drive noise, or None.
    """

    def __init__(
        self,
        world: HouseWorld,
        robot: RobotPhysics,
        waypoints: np.ndarray,
        noise: ActuatorNoise | None,
    ) -> None:
        self._world, self._robot, self.waypoints = world, robot, waypoints
        segment_m = np.linalg.norm(np.diff(waypoints, axis=0), axis=1)
        # Path length from each waypoint to the end (for the stall check).
        self._to_end_m = np.concatenate([np.cumsum(segment_m[::-1])[::-1], [0.0]]).tolist()
        self._end_xy = waypoints.tolist()
        pursuit = world.pursuit_config
        nominal_s = self._to_end_m[0] / pursuit.max_linear_speed_mps
        self._noise = noise
        self._stop_remaining_m = noise.start_drive(self._to_end_m[0]) if noise is not None else None
        cfg = world.config
        self.deadline_s = world.time_s + cfg.timeout_factor * nominal_s + cfg.timeout_margin_s
        """The drive times out at this time (``timeout_factor`` times its nominal duration, plus
        ``timeout_margin_s``)."""
        self._progress = 0
        self._best_remaining = math.inf
        self._last_gain_s = world.time_s
        self.status = "timeout"
        """How the drive ended (``"arrived"``, ``"stopped"``, ``"stalled"``, ``"timeout"``)."""

    def command(self, pose: tuple[float, float, float]) -> tuple[float, float] | None:
        """The wheel speeds (rad/s) for the next tick at ``pose``; None when the robot has
        arrived (``status`` says how the drive ended)."""
        left, right = self._robot.wheel_speeds(self._world.scene.data)
        speed = 0.5 * (left + right) * self._robot.wheel_radius_m
        clearance = self._world.clearance_at_m(pose[0], pose[1])
        cmd = pursuit_step(
            pose, self.waypoints, self._progress, speed, clearance, self._world.pursuit_config
        )
        if cmd.status is PursuitStatus.ARRIVED:
            # A drive doomed to stop whose stop point lies within the goal tolerance stops
            # there: whether a drive fails is decided by its draw alone.
            self.status = "arrived" if self._stop_remaining_m is None else "stopped"
            return None
        self._progress = cmd.progress_index
        left, right = cmd.left_wheel_radps, cmd.right_wheel_radps
        if self._noise is not None:
            left_factor, right_factor = self._noise.wheel_factors()
            left, right = left * left_factor, right * right_factor
        return left, right

    def after_tick(self, pose: tuple[float, float, float]) -> str | None:
        """Checks the drive after a tick: its status when it stopped midway (``"stopped"``) or
        gained too little for ``stall_window_s`` (``"stalled"``), else None."""
        nxt = min(self._progress + 1, len(self._end_xy) - 1)
        x_m, y_m = self._end_xy[nxt]
        remaining = math.hypot(pose[0] - x_m, pose[1] - y_m) + self._to_end_m[nxt]
        if self._stop_remaining_m is not None and remaining <= self._stop_remaining_m:
            self.status = "stopped"
            return self.status
        now_s, cfg = self._world.time_s, self._world.config
        if remaining < self._best_remaining - cfg.stall_progress_m:
            self._best_remaining = remaining
            self._last_gain_s = now_s
        elif now_s - self._last_gain_s > cfg.stall_window_s:
            self.status = "stalled"
            return self.status
        return None


class HouseWorld(SweepEnv):
    """A wheeled robot sweeps a MuJoCo house for events, driving under physics.

    ## Action
    ``Discrete(H * W)`` over the costmap: the goal cell. The robot plans an 8-connected A* path
    on the inflated costmap, smooths it, and drives it with regulated pure pursuit, wheel
    velocities only, until it arrives within the goal tolerance, or fails: no progress for
    ``stall_window_s``, or a time-out (it stops where it is, as the paper's Gazebo robot does).
    With ``wheel_speed_noise`` or ``stop_midway_prob`` the drives are noisy as the paper's
    Gazebo actions are: the same drive takes varying time, and some stop midway (drawn from a
    generator derived from the reset seed, so a seed still fixes the run).
    Valid goals (``info["action_mask"]``) are the free cells of the inflated costmap reachable
    from the robot (less its own with ``wait_action`` off); another goal, or the robot's own
    cell, waits one second.

    ## Observation
    ``Box(0, 1, (3, H, W), float32)``: the costmap (the cubicle where it is now), the robot's
    cell, and ``exp(-alpha * t_d)`` with ``t_d`` the seconds since each cell was last within
    ``detection_radius_m`` of the robot (0 for never). With ``furniture_channel`` (beyond the
    paper) a fourth channel: the cubicle's own blocked cells.

    ## Reward
    The telescoping reward of the paper's Proposition (as in the gridworld), with
    ``info["detections"]`` and ``info["duration_s"]`` (simulated seconds) for the SMDP-rate form.

    ## Events
    The scene's declared sources (periodic or random, fixed or on the cubicle), or, when it
    declares none, ``drawn_events`` sources drawn on free cells from the run seed. Events occur in
    whole simulated seconds; each second the robot sees every cell within the radius.

    Args:
        scene: a loaded scene (``load_scene``); the world owns it from now on.
        config: settings (fresh defaults when None).
        event_instance: seed of drawn sources (scenes without declared sources).
    """

    metadata = {"render_modes": []}  # noqa: RUF012 (Gymnasium's convention)

    def __init__(
        self, scene: Scene, config: HouseConfig | None = None, event_instance: int = 0
    ) -> None:
        self.scene = scene
        self.config = config if config is not None else HouseConfig()
        robot = scene.robot
        self._pursuit = replace(
            self.config.pursuit,
            wheel_radius_m=robot.wheel_radius_m,
            track_width_m=robot.track_width_m,
            max_wheel_speed_radps=robot.max_wheel_speed_radps,
        )
        model = scene.model
        self._substeps = max(1, round(self.config.control_period_s / model.opt.timestep))
        self._ticks_per_s = round(1.0 / (self._substeps * model.opt.timestep))
        if not math.isclose(self._ticks_per_s * self._substeps * model.opt.timestep, 1.0):
            raise HouseError("the control period must divide one second into whole ticks")
        self._rasterizer = CostmapRasterizer(model, scene.data, self.config.costmap)
        self._event_instance = event_instance
        self._furniture_rasterizer = (
            CostmapRasterizer(model, scene.data, self.config.costmap, scene.cubicle_geom_ids)
            if self.config.furniture_channel
            else None
        )
        height, width = self._rasterizer.shape
        channels = 3 if self._furniture_rasterizer is None else FURNITURE_CHANNEL + 1
        channels += self._team_channels
        self.observation_space = spaces.Box(0.0, 1.0, (channels, height, width), np.float32)
        self.action_space = spaces.Discrete(height * width)
        self._disk = sight_disk(self.config.detection_radius_m / self.config.costmap.resolution_m)
        self._ticks = 0
        self._noise: ActuatorNoise | None = None
        self._sight_cells: list[int] = []
        """The robot's cell at each sighting of the step so far (``sight_cells``)."""
        self._sight_times_s: list[float] = []
        """The time of each of them (``sight_times_s``)."""
        self.observer: RunObserver | None = None
        self.costmap_version = -1
        """Counts re-rasterisations (agents rebuild what they derived from the costmap)."""
        self._rebuild_maps()
        rows, cols = np.mgrid[0:height, 0:width]
        res, (ox, oy) = self.costmap.resolution_m, self.costmap.origin_xy_m
        self._cell_xy_m = np.stack([ox + (cols + 0.5) * res, oy + (rows + 0.5) * res])
        """(2, H, W) the world x and y of every cell's centre."""

    # -- maps ---------------------------------------------------------------------------------

    def _rebuild_maps(self) -> None:
        """Re-rasterises the costmap (after the cubicle moved) and everything derived from it."""
        mujoco.mj_kinematics(self.scene.model, self.scene.data)
        self.costmap: Costmap = self._rasterizer.rasterize(self.scene.data)
        self.costmap_version += 1
        self._inflated = self.costmap.inflated()
        self._clearance_m = distance_field_m(
            self.costmap.grid.astype(bool), self.costmap.resolution_m
        )
        if self._inflated.all():
            raise HouseError(
                f"{self.scene.path.name} at {self.costmap.resolution_m:g} m cells has no free "
                "cell once its obstacles are inflated: use a finer --resolution-m"
            )
        free = (~self._inflated).astype(np.uint8)
        _, self._components = cv2.connectedComponents(free, connectivity=4)
        sizes = np.bincount(self._components.ravel())
        sizes[0] = 0  # label 0 is the inflated obstacles
        self._start_cells = np.flatnonzero(self._components.ravel() == int(np.argmax(sizes)))
        """Cells a seeded start is drawn from: the largest free component (not a pocket that the
        inflated costmap cuts off, where the robot could reach nothing)."""
        self._set_obstacles(self.costmap.grid)
        if self._furniture_rasterizer is not None:
            furniture = self._furniture_rasterizer.rasterize(self.scene.data).grid
            self._obs_template[FURNITURE_CHANNEL] = furniture

    _team_channels = 0
    """Observation channels after the house's own (a team's, ``csweep_mj.sim.team_house``)."""

    world_kind = "house"
    """What a policy file names as the kind of world it was trained in."""

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(H, W) of the costmap."""
        return self.costmap.shape

    @property
    def alpha_per_s(self) -> float:
        """Rate of the uncertainty channel."""
        return self.config.alpha_per_s

    @property
    def resolution_m(self) -> float:
        """Edge length of a costmap cell."""
        return self.costmap.resolution_m

    @property
    def floor_extent_m(self) -> tuple[float, float, float, float]:
        """``(x_min, x_max, y_min, y_max)`` of the floor."""
        e = self.scene.floor_extent_m
        return (e.x_min_m, e.x_max_m, e.y_min_m, e.y_max_m)

    @property
    def map_sha256(self) -> str:
        """Hash of the house without its cubicle (static geoms and the grid frame).

        A policy trained in this house fits it whatever the cubicle's pose: recognising the
        moved cubicle is the point of the paper's furniture experiment.
        """
        model, data = self.scene.model, self.scene.data
        ids = self.scene.static_geom_ids
        digest = hashlib.sha256()
        for array in (
            model.geom_type[ids],
            model.geom_size[ids],
            data.geom_xpos[ids],
            data.geom_xmat[ids],
        ):
            digest.update(np.ascontiguousarray(np.round(array, 6)).tobytes())
        digest.update(repr((self.costmap.shape, self.costmap.origin_xy_m)).encode())
        return digest.hexdigest()

    @property
    def furniture_grid(self) -> np.ndarray | None:
        """(H, W) uint8 the cubicle's blocked cells (1), the ``furniture_channel``; None when the
        observation has no such channel."""
        if self._furniture_rasterizer is None:
            return None
        return self._obs_template[FURNITURE_CHANNEL].astype(np.uint8)

    @property
    def free_cells(self) -> np.ndarray:
        """(n,) flat indices of the valid goals now: free inflated cells reachable by the robot."""
        return np.flatnonzero(self._valid_goals())

    def goal_mask(self) -> np.ndarray:
        """(H*W,) bool: the valid goals now (as ``info["action_mask"]``)."""
        return self._valid_goals()

    def inflated_costmap(self) -> np.ndarray:
        """(H, W) bool: obstacles grown by the robot's radius (what the planner avoids)."""
        return self._inflated.copy()

    @property
    def pursuit_config(self) -> PursuitConfig:
        """The controller's settings, with the robot's own wheel geometry."""
        return self._pursuit

    @property
    def cruise_speed_mps(self) -> float:
        """The controller's speed on a straight, clear path."""
        return self._pursuit.max_linear_speed_mps

    @property
    def time_s(self) -> float:
        """Simulated seconds since reset (counted in control ticks, so it carries no drift)."""
        return self._ticks / self._ticks_per_s

    @property
    def robot_cell(self) -> int:
        """The costmap cell under the robot's base."""
        x_m, y_m, _ = self.robot_xy_yaw()
        return self.cell_of(x_m, y_m)

    @property
    def source_positions_m(self) -> np.ndarray:
        """(n, 2) world x, y of this run's event sources (after ``reset``)."""
        return self._location_xy.copy()

    def robot_xy_yaw(self) -> tuple[float, float, float]:
        """The robot's planar pose now."""
        return self.scene.robot.pose(self.scene.data)

    def robot_poses(self) -> list[tuple[float, float, float]]:
        """Every robot's planar pose now (one robot here; a team's in index order)."""
        return [self.robot_xy_yaw()]

    def cell_of(self, x_m: float, y_m: float) -> int:
        """Flat costmap index of the cell holding world point ``(x_m, y_m)``."""
        row, col = self.costmap.world_to_cell(x_m, y_m)
        return row * self.grid_shape[1] + col

    def _valid_goals(self) -> np.ndarray:
        """(H*W,) bool: the reachable free cells, less the robot's own without ``wait_action``."""
        mask = self._reachable_mask().ravel()
        if not self.config.wait_action:
            mask[self._planning_cell()] = False
        return mask

    def _reachable_mask(self) -> np.ndarray:
        """(H, W) bool: free inflated cells connected to the robot's (planning) cell."""
        row, col = divmod(self._planning_cell(), self.grid_shape[1])
        return self._components == self._components[row, col]

    def _planning_cell(self) -> int:
        """The robot's cell, or the nearest free inflated cell when it stands in the margin."""
        x_m, y_m, _ = self.robot_xy_yaw()
        row, col = self.costmap.world_to_cell(x_m, y_m)
        if not self._inflated[row, col]:
            return row * self.grid_shape[1] + col
        rows, cols = np.nonzero(~self._inflated)
        k = int(np.argmin((rows - row) ** 2 + (cols - col) ** 2))
        return int(rows[k]) * self.grid_shape[1] + int(cols[k])

    def event_rate_map(self) -> np.ndarray:
        """(H*W,) float32: the share of the sources' total rate that a robot waiting at each
        cell would see, the sources within ``detection_radius_m`` of the cell's centre summed
        (after ``reset``).

        What the simulator knows and an agent never sees: the target of a training's
        auxiliary head (beyond the paper, ``r_learning``), never an observation.
        """
        rates = np.array([loc.rate_per_s for loc in self.locations])
        seen = np.zeros(self.grid_shape)
        radius = self.config.detection_radius_m
        for (x_m, y_m), rate in zip(self._location_xy, rates, strict=True):
            near = np.hypot(self._cell_xy_m[0] - x_m, self._cell_xy_m[1] - y_m) <= radius
            seen += rate * near
        return (seen / rates.sum()).astype(np.float32).ravel()

    def move_cubicle(self, pose: Pose2D | tuple[float, float, float]) -> None:
        """Moves the cubicle (and its sources) between runs, and re-rasterises the costmap."""
        set_cubicle_pose(self.scene, pose)
        self._rebuild_maps()

    # -- events -------------------------------------------------------------------------------

    def _event_locations(self) -> tuple[EventSpec, tuple[EventLocation, ...], np.ndarray]:
        """The run's event spec, its locations and their (n, 2) world positions."""
        declared = event_sources(self.scene)
        bound = self.config.bound
        if not declared:
            kind = EventKind(self.config.drawn_events)
            if kind is EventKind.PERSON:
                raise HouseError("person events are not available in the house")
            spec = EventSpec(kind, bound, self._event_instance)
            free = np.flatnonzero(self._reachable_mask().ravel())
            locations = draw_locations(spec, free)
            width = self.grid_shape[1]
            xy = np.array(
                [self.costmap.cell_to_world(*divmod(loc.cell, width)) for loc in locations]
            )
            return spec, locations, xy
        spec = EventSpec(EventKind.PERIODIC, bound, self._event_instance)
        locations = []
        for source in declared:
            x_m, y_m = source.position_m[:2]
            wall = static_geom_at(self.scene, source.position_m)
            if wall is not None:
                raise HouseError(
                    f"event source {source.name} at ({x_m:g}, {y_m:g}) m is inside geom {wall}: "
                    "the robot can never see it"
                )
            cell = self.cell_of(x_m, y_m)
            if source.period_s is not None:
                period = int(source.period_s)  # a whole number of seconds (the scene's check)
                locations.append(EventLocation(cell=cell, rate_per_s=1.0 / period, period_s=period))
            else:
                rate = float(source.rate_per_s)
                if not 0 < rate <= 1:
                    raise HouseError(f"source {source.name}: rate must be in (0, 1] per second")
                locations.append(EventLocation(cell=cell, rate_per_s=rate, probability=rate))
        xy = np.array([s.position_m[:2] for s in declared])
        return spec, tuple(locations), xy

    # -- Gymnasium API ------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts a run: the robot at rest on a seeded cell of the largest free component (or at
        ``options["start_xy_m"]``).

        Options:
            start_xy_m: (x, y) start position; it must lie on a reachable free cell.
            start_cell: flat index of the start cell (alternative to ``start_xy_m``).
            time_limit_s: see ``set_time_limit``.
        """
        super().reset(seed=seed)
        options = options or {}
        width = self.grid_shape[1]
        if "start_xy_m" in options:
            x_m, y_m = (float(v) for v in options["start_xy_m"])
            row, col = self.costmap.world_to_cell(x_m, y_m)
            if self._inflated[row, col]:
                raise HouseError(
                    f"start ({x_m:g}, {y_m:g}) m is not on free space (too close to an obstacle)"
                )
        else:
            start = options.get("start_cell")
            if start is None:
                start = int(self.np_random.choice(self._start_cells))
            elif self._inflated.ravel()[int(start)]:
                raise HouseError(f"start cell {start} is not free")
            x_m, y_m = self.costmap.cell_to_world(*divmod(int(start), width))
        yaw = float(self.np_random.uniform(-math.pi, math.pi))
        self._place_robot(x_m, y_m, yaw)
        self._last_xy = (x_m, y_m)
        return self._begin_run(float(options.get("time_limit_s", math.inf)))

    def _begin_run(self, time_limit_s: float) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts the run once the robot stands at its start: the sources and their events, the
        drive noise and the counters, then the sighting at time 0; returns the reset's
        observation and info."""
        free = np.flatnonzero(~self._inflated.ravel())
        self._reset_sweep(time_limit_s)
        spec, self.locations, self._location_xy = self._event_locations()
        self.event_spec = spec
        self.dps_upper_bound = float(sum(loc.rate_per_s for loc in self.locations))
        self.events = EventField(spec, self.locations, None, free, self.np_random, self.metrics)
        if self.observer is not None:
            source_of_cell = {loc.cell: i for i, loc in enumerate(self.locations)}
            observer = self.observer

            def on_detection(cell: int, occurred_s: int, seen_s: int) -> None:
                observer.on_detection(float(seen_s), source_of_cell[cell], float(occurred_s))

            self.events.detection_listener = on_detection
        self._noise = self._actuator_noise()
        self._ticks = 0
        self._event_second = 0
        self.distance_m = 0.0
        self.failures = 0
        self.collisions = 0
        self._colliding = False
        self._mask = self._valid_goals()
        if self.observer is not None:
            self.observer.on_reset(self)
        self._sight_cells, self._sight_times_s = [], []
        visits = self._sight(0)
        detected = self.events.advance_visits(visits, 0)
        return self._observation(), self._info(0.0, detected, -1.0, invalid=False, status="reset")

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Plans to the goal cell ``action`` and drives there under physics."""
        goal = self._goal_of(action)
        t0 = self.time_s
        start = self._planning_cell()
        invalid = not self._mask[goal]
        detected: list[int] = []
        self._sight_cells, self._sight_times_s = [], []
        if invalid or goal == start:
            if self.observer is not None:
                xy = self.costmap.cell_to_world(*divmod(goal, self.grid_shape[1]))
                self.observer.on_decision(t0, goal, xy, None)
            status = self._wait(1.0, detected)
        else:
            status = self._drive(start, goal, detected)
        duration = self.time_s - t0
        reward = self._end_decision(len(detected))
        self._mask = self._valid_goals()
        truncated = self._truncated()
        info = self._info(duration, detected, t0, invalid=invalid, status=status)
        if self.observer is not None:
            self.observer.on_step(self, info)
        return self._observation(), reward, False, truncated, info

    def _actuator_noise(self) -> ActuatorNoise | None:
        """The run's drive noise (None when off), from a generator spawned off ``np_random``.

        A spawned generator leaves ``np_random``'s own stream (the events') untouched, and noise
        that is off spawns nothing.
        """
        if not self.config.actuator_noise:
            return None
        return self._noise_from(self.np_random.spawn(1)[0])

    def _noise_from(self, generator: np.random.Generator) -> ActuatorNoise:
        """A robot's drive noise, as the settings ask for it, drawn from ``generator``."""
        cfg = self.config
        return ActuatorNoise(
            generator,
            wheel_speed_noise=cfg.wheel_speed_noise,
            correlation_s=cfg.wheel_noise_correlation_s,
            control_period_s=self._substeps * self.scene.model.opt.timestep,
            stop_prob=cfg.stop_midway_prob,
        )

    # -- driving ------------------------------------------------------------------------------

    def planned_path(self, goal: int) -> np.ndarray:
        """(m, 2) the smoothed waypoints in metres that a step to ``goal`` would drive from
        where the robot stands (as ``step`` plans them).

        Raises:
            NoPathError: the goal cannot be reached.
        """
        return self._plan(self._planning_cell(), int(goal))

    def _plan(self, start: int, goal: int) -> np.ndarray:
        """(m, 2) smoothed waypoints in metres from the robot to ``goal``.

        The path runs from the planning cell ``start``. When that is the robot's own cell, the
        robot's position replaces its centre; when the robot stands in the inflated margin, it
        first drives to the centre of ``start`` (the nearest free cell): a straight line from the
        margin to the path's next waypoint was never checked and can cut through the obstacle.
        """
        width = self.grid_shape[1]
        blocked = self._planning_grid()
        path = astar(blocked, divmod(start, width), divmod(goal, width))
        cells = smooth_path(blocked, path.cells)
        res = self.costmap.resolution_m
        ox, oy = self.costmap.origin_xy_m
        xy = np.column_stack([ox + (cells[:, 1] + 0.5) * res, oy + (cells[:, 0] + 0.5) * res])
        x_m, y_m, _ = self.robot_xy_yaw()
        if self.cell_of(x_m, y_m) == start:
            xy[0] = (x_m, y_m)
            return xy
        return np.vstack([(x_m, y_m), xy])

    def _planning_grid(self) -> np.ndarray:
        """(H, W) bool: what the planner avoids, the inflated costmap (a team adds the other
        robots)."""
        return self._inflated

    def _drive(self, start: int, goal: int, detected: list[int]) -> str:
        """Plans to ``goal`` and follows the path (a one-second wait when there is none)."""
        try:
            waypoints = self._plan(start, goal)
        except NoPathError:
            return self._wait(1.0, detected)
        if self.observer is not None:
            goal_xy = self.costmap.cell_to_world(*divmod(goal, self.grid_shape[1]))
            self.observer.on_decision(self.time_s, goal, goal_xy, waypoints)
        return self._follow(waypoints, detected)

    # -- how the robot moves (physics here; ``csweep_mj.sim.house_model`` overrides these) ---

    def _place_robot(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        """Puts the robot at rest at a pose, the simulation reset around it."""
        data, model = self.scene.data, self.scene.model
        mujoco.mj_resetData(model, data)
        self.scene.robot.place(data, x_m, y_m, yaw_rad)
        mujoco.mj_forward(model, data)

    def _follow(self, waypoints: np.ndarray, detected: list[int]) -> str:
        """Drives the (m, 2) waypoints under physics with pure pursuit; returns the status."""
        robot, data = self.scene.robot, self.scene.data
        drive = Drive(self, robot, waypoints, self._noise)
        t_start = self.time_s
        status = "timeout"
        pose = robot.pose(data)
        while self.time_s < min(drive.deadline_s, self.time_limit_s) - TIME_EPS_S:
            wheels = drive.command(pose)
            if wheels is None:
                status = drive.status
                break
            robot.set_wheel_speeds(data, *wheels)
            pose = self._tick(detected)
            ended = drive.after_tick(pose)
            if ended is not None:
                status = ended
                break
        else:
            if self.time_s >= self.time_limit_s - TIME_EPS_S:
                status = "time-limit"
        robot.set_wheel_speeds(data, 0.0, 0.0)
        if status in FAILED_DRIVES:
            self.failures += 1
        if self.time_s == t_start:  # already at the goal: a decision takes at least one tick
            self._wait(self.config.control_period_s, detected)
        return status

    def clearance_at_m(self, x_m: float, y_m: float) -> float:
        """Distance from the cell holding ``(x_m, y_m)`` to the nearest obstacle."""
        row, col = self.costmap.world_to_cell(x_m, y_m)
        return float(self._clearance_m[row, col])

    def _wait(self, seconds: float, detected: list[int]) -> str:
        self.scene.robot.set_wheel_speeds(self.scene.data, 0.0, 0.0)
        end = min(self.time_s + seconds, self.time_limit_s)
        while self.time_s < end - TIME_EPS_S:
            self._tick(detected)
        return "waited"

    def _tick(self, detected: list[int]) -> tuple[float, float, float]:
        """One control period of physics, then the once-a-second sighting and health checks.

        Returns:
            The robot's pose after it.
        """
        data = self.scene.data
        x0, y0 = self._last_xy
        mujoco.mj_step(self.scene.model, data, nstep=self._substeps)
        self._ticks += 1
        pose = self.robot_xy_yaw()
        self._last_xy = pose[:2]
        self.distance_m += math.hypot(pose[0] - x0, pose[1] - y0)
        if self.observer is not None:
            self.observer.on_tick(self.time_s, pose)
        colliding = self.scene.robot.is_colliding(data)
        self.collisions += colliding and not self._colliding
        self._colliding = colliding
        second = self._ticks // self._ticks_per_s
        if second > self._event_second:
            check_robot(self.scene)
            self._event_second = second
            detected.extend(self.events.advance_visits(self._sight(second), second))
        return pose

    def _sight(self, second: int) -> dict[int, list[int]]:
        """Marks what the robot sees now (and logs the sighting for the step's info); returns
        the sources it sees, as visits at ``second``."""
        x_m, y_m, _ = self.robot_xy_yaw()
        return {int(i): [second] for i in self._sight_at(x_m, y_m)}

    def _sight_at(self, x_m: float, y_m: float) -> np.ndarray:
        """Marks a sighting from ``(x_m, y_m)`` now; returns the indices of the sources in
        sight."""
        cell, t_s = self.cell_of(x_m, y_m), self.time_s
        mark_seen(self._last_seen, cell, t_s, self._disk)
        self._sight_cells.append(cell)
        self._sight_times_s.append(t_s)
        d2 = np.sum((self._location_xy - (x_m, y_m)) ** 2, axis=1)
        return np.flatnonzero(d2 <= self.config.detection_radius_m**2)

    # -- info ---------------------------------------------------------------------------------

    def _info(
        self, duration_s: float, detected: list[int], t0_s: float, *, invalid: bool, status: str
    ) -> dict[str, Any]:
        """The step's info: the common keys (every cell of the step's discs seen, and the
        discs' centres as sightings), then the house's own."""
        seen = np.flatnonzero(self._last_seen.ravel() > t0_s)
        return {
            **self._sweep_info(
                duration_s=duration_s,
                seen_cells=seen,
                seen_times_s=self._last_seen.ravel()[seen],
                sight_cells=self._sight_cells,
                sight_times_s=self._sight_times_s,
                detected=detected,
                invalid=invalid,
            ),
            "status": status,
            "distance_m": self.distance_m,
            "failures": self.failures,
            "collisions": self.collisions,
        }
