"""A fast model of the MuJoCo house, for training: the house world without its physics.

``HouseModelWorld`` is ``HouseWorld`` (the same costmap, planner and smoothed A* path, the same
once-a-second sightings within 2 m, the same event sources and actuator-noise draws, the same
world contract) with one thing replaced: the robot follows its path *kinematically*. A drive of
a path of length ``L`` metres that turns ``theta`` radians in all (its first heading against the
robot's, then at every waypoint) takes

    ``duration_s = seconds_per_m * L + seconds_per_rad * theta + overhead_s``

(``DriveTime``, fitted on physics drives in every shipped scene: ``eval/house_model.md``), the
robot moving along the path at a uniform speed over that time and seen where it is at each
whole second. With wheel-speed noise the duration is scaled by ``1 + e``, ``e`` drawn per drive
with the relative spread the physics drives showed; a drive doomed to stop midway (the same
``ActuatorNoise`` draw as under physics) covers its drawn fraction of the path. A wait is the
robot standing still. Nothing collides, stalls or times out in the model.

**The cubicle randomised** (``CubicleDraws``, beyond the paper's twelve poses): at every reset
the cubicle takes a pose drawn uniformly (centre in the scene's ``cubicle_region``, yaw in
[-180, 180) degrees) among those where

* its whole footprint (its collision boxes) lies in the region and overlaps no static geom;
* the house stays connected: every cell reachable without the cubicle that lies more than
  ``clear_of_cubicle_m`` from its centre is still reachable (a cubicle never closes a door);
* every event source has a reachable cell within the detection radius;
* it lies farther than ``exclude_radius_m`` or ``exclude_yaw_deg`` from every excluded pose
  (held-out poses stay unseen).

The desk's source moves with the cubicle, since it is a site of the cubicle's body. Each reset
then starts the robot on a seeded cell of the largest free component, as the house does.

**Branching** (``snapshot`` and ``restore``): the whole state of a run (clock, pose, last-seen
grid, pending events, metrics, random streams, the cubicle's pose) can be saved and put back,
so a trainer can try other goals from one state and keep their real outcomes.

A policy trained in the model fits the house itself: the model has the house's identity
(``world_kind``, map hash, grid, channels, alpha).
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from csweep_mj.sim.actuator_noise import ActuatorNoise
from csweep_mj.sim.costmap import CostmapRasterizer
from csweep_mj.sim.house_data import file_sha256
from csweep_mj.sim.house_env import HouseConfig, HouseError, HouseWorld
from csweep_mj.sim.scene import (
    Pose2D,
    Scene,
    SceneError,
    cubicle_pose,
    load_scene,
    set_cubicle_pose,
)

Pose = tuple[float, float, float]
"""A cubicle pose ``(x_m, y_m, yaw_rad)``."""


@dataclass(frozen=True)
class DriveTime:
    """How long the physics robot takes to drive a smoothed path (fitted on physics).

    ``duration_s = seconds_per_m * length_m + seconds_per_rad * turn_rad + overhead_s``; with
    wheel-speed noise ``sigma`` the duration is multiplied by ``1 + e``, ``e ~ N(0, (sd_per_noise
    * sigma)^2)`` (clipped at -0.5). The defaults are the fit of ``eval/house_model.md``.

    Attributes:
        seconds_per_m: seconds per metre of path (the inverse of the mean speed).
        seconds_per_rad: seconds per radian of heading change.
        overhead_s: seconds every drive takes besides (starting, slowing down at the goal).
        sd_per_noise: the relative spread of a drive's duration per unit of wheel noise.
    """

    seconds_per_m: float = 1.6343740929188852
    seconds_per_rad: float = 0.6168926104085708
    overhead_s: float = 0.9211283327417596
    sd_per_noise: float = 0.3653836472215523

    def duration_s(self, length_m: float, turn_rad: float) -> float:
        """The noiseless duration of a drive of ``length_m`` turning ``turn_rad`` in all."""
        return self.seconds_per_m * length_m + self.seconds_per_rad * turn_rad + self.overhead_s


@dataclass(frozen=True)
class CubicleDraws:
    """How the model places the cubicle (module docstring).

    Attributes:
        randomize: draw a new pose at every reset (False: the scene's pose stays).
        exclude_poses: poses ``(x_m, y_m, yaw_rad)`` never drawn (held out for evaluation).
        exclude_radius_m: a pose within this distance of an excluded pose ...
        exclude_yaw_deg: ... and within this yaw of it is excluded too.
        clear_of_cubicle_m: cells farther than this from the cubicle's centre must stay
            reachable (the footprint's half-diagonal, 1.77 m, plus the robot's radius and a
            margin).
        max_tries: draws before giving up (an error: the region has no room for the cubicle).
    """

    randomize: bool = True
    exclude_poses: tuple[Pose, ...] = ()
    exclude_radius_m: float = 1.0
    exclude_yaw_deg: float = 20.0
    clear_of_cubicle_m: float = 2.5
    max_tries: int = 1000

    def excludes(self, pose: Pose) -> bool:
        """Whether ``pose`` lies within the exclusion of an excluded pose."""
        return any(
            math.hypot(pose[0] - p[0], pose[1] - p[1]) <= self.exclude_radius_m
            and abs(math.degrees(math.remainder(pose[2] - p[2], math.tau))) <= self.exclude_yaw_deg
            for p in self.exclude_poses
        )


@dataclass(frozen=True)
class ModelConfig:
    """Settings of the house model.

    Attributes:
        drive: the drive-time fit.
        cubicle: how the cubicle is placed.
    """

    drive: DriveTime = field(default_factory=DriveTime)
    cubicle: CubicleDraws = field(default_factory=CubicleDraws)

    @classmethod
    def from_dict(cls, values: dict[str, Any]) -> ModelConfig:
        """The settings from ``dataclasses.asdict`` of one (a policy's metadata).

        Raises:
            HouseError: a name that is not a setting.
        """
        try:
            draws = dict(values.get("cubicle", {}))
            draws["exclude_poses"] = tuple(tuple(p) for p in draws.get("exclude_poses", ()))
            return cls(DriveTime(**values.get("drive", {})), CubicleDraws(**draws))
        except TypeError as error:
            raise HouseError(f"not house-model settings: {error}") from None


@dataclass(frozen=True)
class PathGeometry:
    """A smoothed path as the drive-time fit reads it: its segments of non-zero length.

    Attributes:
        points: (k + 1, 2) the segments' ends, metres.
        lengths_m: (k,) each segment's length.
        headings_rad: (k,) each segment's heading.
        turns_rad: (k,) the heading change at each segment's start (the first against the
            robot's heading), wrapped to [0, pi].
    """

    points: np.ndarray
    lengths_m: np.ndarray
    headings_rad: np.ndarray
    turns_rad: np.ndarray

    @classmethod
    def of(cls, waypoints: np.ndarray, yaw_rad: float) -> PathGeometry:
        """The geometry of ``(m, 2)`` waypoints for a robot heading ``yaw_rad`` at the first."""
        steps = np.diff(waypoints, axis=0)
        lengths = np.hypot(steps[:, 0], steps[:, 1])
        moving = lengths > 0
        headings = np.arctan2(steps[moving, 1], steps[moving, 0])
        changes = np.diff(headings, prepend=yaw_rad)
        return cls(
            points=np.vstack([waypoints[:1], waypoints[1:][moving]]),
            lengths_m=lengths[moving],
            headings_rad=headings,
            turns_rad=np.abs(np.remainder(changes + np.pi, 2 * np.pi) - np.pi),
        )

    @property
    def length_m(self) -> float:
        """The path's length."""
        return float(self.lengths_m.sum())

    @property
    def turn_rad(self) -> float:
        """Its heading changes in all."""
        return float(self.turns_rad.sum())


@dataclass(frozen=True)
class KinematicDrive:
    """A drive as the model runs it: ``ticks`` control periods along ``path`` at a uniform
    speed, the robot at ``pose_at(k)`` after the k-th.

    Attributes:
        path: the path's geometry.
        arc_m: (k + 1,) the arc length at each segment's start, then the path's length.
        ticks: control periods the drive takes.
        status: how it ends: ``"arrived"``, ``"stopped"`` (midway, actuator noise) or
            ``"time-limit"``.
        covered_m: the length of path it covers at most (less than the path's when stopped).
        speed_m_per_tick: its speed.
    """

    path: PathGeometry
    arc_m: np.ndarray
    ticks: int
    status: str
    covered_m: float
    speed_m_per_tick: float

    def pose_at(self, tick: int) -> tuple[float, float, float]:
        """The robot's pose after ``tick`` control periods of the drive."""
        path, arc = self.path, self.arc_m
        s = min(tick * self.speed_m_per_tick, self.covered_m)
        k = min(int(np.searchsorted(arc, s, side="right")) - 1, len(path.lengths_m) - 1)
        f = (s - arc[k]) / path.lengths_m[k]
        x_m, y_m = path.points[k] + f * (path.points[k + 1] - path.points[k])
        return float(x_m), float(y_m), float(path.headings_rad[k])

    @property
    def distance_m(self) -> float:
        """The distance it drives in its ``ticks``."""
        return float(min(self.ticks * self.speed_m_per_tick, self.covered_m))


@dataclass(frozen=True)
class _Snapshot:
    """A run's whole state (``HouseModelWorld.snapshot``)."""

    scalars: dict[str, Any]
    arrays: dict[str, np.ndarray]
    objects: tuple[Any, ...]
    cubicle: Pose | None


class HouseModelWorld(HouseWorld):
    """The house with its drives modelled kinematically (see the module docstring).

    Args:
        scene: a loaded scene; the world owns it from now on.
        config: the house settings (fresh defaults when None).
        event_instance: seed of drawn sources (scenes without declared sources).
        model: the model's settings (fresh defaults when None).

    Raises:
        HouseError: the cubicle is to be randomised in a scene without one.
    """

    def __init__(
        self,
        scene: Scene,
        config: HouseConfig | None = None,
        event_instance: int = 0,
        model: ModelConfig | None = None,
    ) -> None:
        self.model_config = model if model is not None else ModelConfig()
        self._pose = scene.robot.pose(scene.data)
        super().__init__(scene, config, event_instance)
        if self.model_config.cubicle.randomize and scene.cubicle_body_id is None:
            raise HouseError(f"{scene.path.name} has no cubicle to randomise")
        static = CostmapRasterizer(
            scene.model, scene.data, self.config.costmap, scene.static_geom_ids
        ).rasterize(scene.data)
        self._house_cells = _largest_component(~static.inflated())
        """(H, W) bool: the cells reachable in the house without its cubicle."""

    @property
    def draws_own_start(self) -> bool:
        """A randomised layout changes the free cells at each reset: the world draws its start
        (``core.world``)."""
        return self.model_config.cubicle.randomize

    # -- the cubicle ----------------------------------------------------------------------------

    def _draw_cubicle(self, rng: np.random.Generator) -> None:
        """Moves the cubicle to a pose drawn from ``rng`` (module docstring's rules).

        Raises:
            HouseError: no valid pose in ``max_tries`` draws.
        """
        draws = self.model_config.cubicle
        region = self.scene.cubicle_region_m
        for _ in range(draws.max_tries):
            pose = (
                float(rng.uniform(region.x_min_m, region.x_max_m)),
                float(rng.uniform(region.y_min_m, region.y_max_m)),
                float(rng.uniform(-math.pi, math.pi)),
            )
            if draws.excludes(pose) or not self._footprint_in_region(pose):
                continue
            try:
                set_cubicle_pose(self.scene, pose, ignore_robot=True)
            except SceneError:  # it overlaps a static geom
                continue
            self._rebuild_maps()
            if self._layout_ok(pose):
                return
        raise HouseError(
            f"no cubicle pose fits {self.scene.path.name}'s cubicle region in {draws.max_tries} "
            "draws"
        )

    def _footprint_in_region(self, pose: Pose) -> bool:
        """Whether the cubicle's collision boxes at ``pose`` lie inside the region."""
        region = self.scene.cubicle_region_m
        model = self.scene.model
        c, s = math.cos(pose[2]), math.sin(pose[2])
        for geom in self.scene.cubicle_geom_ids:
            local = model.geom_pos[geom][:2]
            half = model.geom_size[geom][:2]
            for dx, dy in ((-1, -1), (-1, 1), (1, -1), (1, 1)):
                x_l, y_l = local[0] + dx * half[0], local[1] + dy * half[1]
                x_m, y_m = pose[0] + c * x_l - s * y_l, pose[1] + s * x_l + c * y_l
                if not region.contains(x_m, y_m):
                    return False
        return True

    def _layout_ok(self, pose: Pose) -> bool:
        """Whether the cubicle, just placed at ``pose``, leaves the house as the rules ask."""
        main = self._components.ravel()[self._start_cells[0]]
        reachable = self._components == main
        far = np.hypot(self._cell_xy_m[0] - pose[0], self._cell_xy_m[1] - pose[1])
        far = far > self.model_config.cubicle.clear_of_cubicle_m
        if np.any(self._house_cells & far & ~reachable):
            return False
        radius = self.config.detection_radius_m
        for source in self._source_xy():
            near = np.hypot(self._cell_xy_m[0] - source[0], self._cell_xy_m[1] - source[1])
            if not np.any(reachable & (near <= radius)):
                return False
        return True

    def _source_xy(self) -> np.ndarray:
        """(n, 2) world x, y of the scene's declared sources where they are now."""
        from csweep_mj.sim.scene import event_sources

        return np.array([s.position_m[:2] for s in event_sources(self.scene)]).reshape(-1, 2)

    # -- Gymnasium API --------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts a run as ``HouseWorld.reset`` does, the cubicle first drawn anew when
        ``CubicleDraws.randomize`` (from the seeded generator, before the start)."""
        draws = self.model_config.cubicle
        if draws.randomize:
            super(HouseWorld, self).reset(seed=seed)  # seeds np_random (SweepEnv, gym.Env)
            self._draw_cubicle(self.np_random)
            seed = None  # already seeded: HouseWorld.reset goes on from the same stream
        return super().reset(seed=seed, options=options)

    # -- branching ------------------------------------------------------------------------------

    def snapshot(self) -> _Snapshot:
        """The run's whole state now, for ``restore``."""
        if self.observer is not None:
            raise HouseError("a recorded run cannot branch")
        names = ("_ticks", "_event_second", "_pose", "_last_xy", "distance_m", "failures")
        names += ("_n", "_phi", "_prev_phi", "_prev_t_s", "time_limit_s")
        return _Snapshot(
            scalars={name: getattr(self, name) for name in names},
            arrays={"_last_seen": self._last_seen.copy(), "_mask": self._mask.copy()},
            objects=copy.deepcopy((self.events, self.metrics, self._np_random, self._noise)),
            cubicle=cubicle_pose(self.scene),
        )

    def restore(self, snapshot: _Snapshot) -> None:
        """Puts back a state ``snapshot`` took (it can be restored again afterwards)."""
        for name, value in snapshot.scalars.items():
            setattr(self, name, value)
        for name, value in snapshot.arrays.items():
            setattr(self, name, value.copy())
        self.events, self.metrics, self._np_random, self._noise = copy.deepcopy(snapshot.objects)
        if snapshot.cubicle is not None and cubicle_pose(self.scene) != snapshot.cubicle:
            set_cubicle_pose(self.scene, snapshot.cubicle, ignore_robot=True)
            self._rebuild_maps()

    # -- how the robot moves: kinematically ---------------------------------------------------

    def robot_xy_yaw(self) -> tuple[float, float, float]:
        """The robot's planar pose now (the model's own, not the physics state's)."""
        return self._pose

    def _place_robot(self, x_m: float, y_m: float, yaw_rad: float) -> None:
        self._pose = (float(x_m), float(y_m), float(yaw_rad))

    def _follow(self, waypoints: np.ndarray, detected: list[int]) -> str:
        """Drives along the waypoints at a uniform speed for the fitted duration."""
        path = PathGeometry.of(waypoints, self._pose[2])
        if path.lengths_m.size == 0:
            return self._wait(self.config.control_period_s, detected)
        drive = self._kinematic_drive(path, self._noise)
        self._advance(drive.ticks, drive.pose_at, detected)
        self.distance_m += drive.distance_m
        if drive.status == "stopped":
            self.failures += 1
        return drive.status

    def _kinematic_drive(self, path: PathGeometry, noise: ActuatorNoise | None) -> KinematicDrive:
        """How the model drives ``path`` from now (``noise``: the robot's drive noise, drawn
        from here), cut short at the time limit."""
        arc = np.concatenate([[0.0], np.cumsum(path.lengths_m)])
        stop_remaining_m = noise.start_drive(float(arc[-1])) if noise is not None else None
        covered_m = float(arc[-1]) if stop_remaining_m is None else arc[-1] - stop_remaining_m
        turn_rad = float(path.turns_rad[arc[:-1] < covered_m].sum()) if covered_m > 0 else 0.0
        duration_s = self.model_config.drive.duration_s(covered_m, turn_rad)
        if noise is not None:  # a slow pair of wheels makes a long drive (ActuatorNoise)
            spread = self.model_config.drive.sd_per_noise * self.config.wheel_speed_noise
            duration_s *= 1.0 + max(-spread * noise.drive_error(), -0.5)
        tps = self._ticks_per_s
        ticks = max(1, math.ceil(duration_s * tps - 1e-9))
        status = "arrived" if stop_remaining_m is None else "stopped"
        left = self._ticks_left(ticks)
        if left < ticks:
            ticks, status = left, "time-limit"
        return KinematicDrive(path, arc, ticks, status, covered_m, covered_m / (duration_s * tps))

    def _ticks_left(self, ticks: int) -> int:
        """``ticks``, or fewer where the time limit comes first."""
        if not math.isfinite(self.time_limit_s):
            return ticks
        return max(min(ticks, round((self.time_limit_s - self.time_s) * self._ticks_per_s)), 0)

    def _wait(self, seconds: float, detected: list[int]) -> str:
        end = min(self.time_s + seconds, self.time_limit_s)
        ticks = max(round((end - self.time_s) * self._ticks_per_s), 0)
        pose = self._pose
        self._advance(ticks, lambda tick: pose, detected)
        return "waited"

    def _advance(self, ticks: int, pose_at: Any, detected: list[int]) -> None:
        """Runs ``ticks`` control periods, the robot at ``pose_at(k)`` after the k-th, seen
        (and the events run) at every whole second, as ``HouseWorld._tick`` does."""
        start, tps = self._ticks, self._ticks_per_s
        if self.observer is not None:  # a recording: every tick's pose
            for k in range(1, ticks + 1):
                self._ticks = start + k
                self._pose = pose_at(k)
                self.observer.on_tick(self.time_s, self._pose)
                self._sight_if_due(detected)
        else:  # training: only the whole seconds matter
            for second in range(start // tps + 1, (start + ticks) // tps + 1):
                self._ticks = second * tps
                self._pose = pose_at(self._ticks - start)
                self._sight_if_due(detected)
        self._ticks = start + ticks
        self._pose = pose_at(ticks)
        self._last_xy = self._pose[:2]

    def _sight_if_due(self, detected: list[int]) -> None:
        second = self._ticks // self._ticks_per_s
        if second > self._event_second:
            self._event_second = second
            detected.extend(self.events.advance_visits(self._sight(second), second))


def _largest_component(free: np.ndarray) -> np.ndarray:
    """(H, W) bool: the largest 4-connected component of ``free``."""
    _, labels = cv2.connectedComponents(free.astype(np.uint8), connectivity=4)
    sizes = np.bincount(labels.ravel())
    sizes[0] = 0
    return labels == int(np.argmax(sizes))


@dataclass(frozen=True)
class HouseModelSpec:
    """The house model from plain values (a ``WorldFactory``).

    Attributes:
        scene: the scene file.
        house: the house settings (cell size, noise, ...).
        model: the model's settings (drive-time fit, cubicle draws).
        eval_poses: cubicle poses ``(x_m, y_m, yaw_rad)`` of the greedy evaluations (one model
            world each, the cubicle fixed there); they are excluded from the draws too. None:
            one evaluation world like the training one.
        event_instance: seed of drawn sources (scenes that declare none).
        robots: robots sweeping together (beyond the paper; more than one:
            ``csweep_mj.sim.team_house_model``).
        team_channel: a team's observation channel of the other robots' cells and goals.
    """

    scene: str = ""
    house: HouseConfig = field(default_factory=HouseConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    eval_poses: tuple[Pose, ...] = ()
    event_instance: int = 0
    robots: int = 1
    team_channel: bool = False

    def training_model(self) -> ModelConfig:
        """The model's settings with the evaluation poses excluded from the draws."""
        draws = self.model.cubicle
        excluded = tuple(draws.exclude_poses) + tuple(p for p in self.eval_poses)
        return replace(self.model, cubicle=replace(draws, exclude_poses=excluded))

    def make(self) -> HouseModelWorld:
        """A fresh training world."""
        return self._world(load_scene(self.scene), self.training_model())

    def make_eval_worlds(self) -> list[HouseModelWorld]:
        """One model world per evaluation pose, the cubicle fixed there."""
        fixed = replace(self.model, cubicle=replace(self.model.cubicle, randomize=False))
        if not self.eval_poses:
            return [self.make()]
        return [
            self._world(load_scene(self.scene, cubicle_pose=Pose2D(*pose)), fixed)
            for pose in self.eval_poses
        ]

    def physics_world(self, pose: Pose) -> HouseWorld:
        """The physics world the model stands for, the cubicle at ``pose``: the same scene,
        settings, sources (the scene's own, or those ``event_instance`` draws) and team."""
        from csweep_mj.sim.team_house import physics_world  # it builds on this module

        scene = load_scene(self.scene, cubicle_pose=Pose2D(*pose), robots=self.robots)
        return physics_world(scene, self.house, self.event_instance, self.robots, self.team_channel)

    def _world(self, scene: Scene, model: ModelConfig) -> HouseModelWorld:
        """The model world of ``scene`` (a team's where ``robots`` > 1)."""
        from csweep_mj.sim.team_house_model import model_world  # it builds on this module

        return model_world(
            scene, self.house, self.event_instance, model, self.robots, self.team_channel
        )

    def details(self, world: HouseModelWorld) -> dict[str, Any]:
        """How the world was built, for the policy metadata."""
        from dataclasses import asdict

        extent = world.scene.floor_extent_m
        region = world.scene.cubicle_region_m
        team = {"robots": self.robots, "team_channel": self.team_channel}
        return {
            "scene": Path(self.scene).name,
            "scene_sha256": file_sha256(self.scene),
            "resolution_m": world.costmap.resolution_m,
            "floor_extent_m": [extent.x_min_m, extent.x_max_m, extent.y_min_m, extent.y_max_m],
            "alpha_per_s": world.config.alpha_per_s,
            "house": asdict(self.house),
            "model": asdict(self.training_model()),
            "cubicle_region_m": [region.x_min_m, region.x_max_m, region.y_min_m, region.y_max_m],
            "eval_poses": [list(p) for p in self.eval_poses],
            **(team if self.robots > 1 else {}),
        }
