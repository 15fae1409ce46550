"""Several robots sweep the MuJoCo house, each a body under physics (beyond the paper).

``TeamHouseWorld`` is the house with ``N >= 2`` robots, the house half of the team setting
whose gridworld half is ``csweep_mj.core.team_gridworld`` (the same contract: a robot index per
step, one event field and one clock, asynchronous decisions):

* ``step(action)`` gives the goal of the robot whose decision is due (``info["robot"]``), then
  runs the physics, every robot driving in the same control ticks, until a robot's decision is
  due again. Decisions due at one tick are asked for one after another, robot by robot, with no
  time passing in between (and a reward of 0 for each but the first).
* Every robot plans as the single robot does (A* on the inflated costmap, smoothed, then
  regulated pure pursuit, ``csweep_mj.sim.house_env.Drive``), and its planner sees the other
  robots' footprints as obstacles at planning time: a disc of two chassis radii plus
  ``AvoidanceConfig.footprint_margin_m`` around each other robot's centre.
* Every second each robot sees its 2 m disc; an event counts once, for the first robot (by
  index) that sees its source. The observation's robot channel holds the deciding robot's
  cell; with ``team_channel`` a last channel holds the other robots' cells and goals.

Avoidance (stop and yield): a robot that would drive towards another robot standing within
``hold_distance_m`` (centre to centre, within ``hold_cone_deg`` of its direction of travel; or
closing in on one so that, at their closest approach within ``near_horizon_s``, the chassis
would be nearer than ``near_gap_m``) holds for that tick: it keeps only the turn its controller
asks for, on the spot (the chassis is round, so turning never touches anyone), and so turns out
of the way when its path leads round the other. Lower indices have the right of way: a robot
held ``yield_after_s`` by a robot of lower index ends its decision (status ``"yielded"``) and
chooses again, and its new plan goes around the other's footprint. A robot held by one of higher
index waits for it to leave or yield, and at worst ends its decision as a stuck drive does after
``HouseConfig.stall_window_s``, but as ``"blocked"`` (counted in ``blocks``, not in
``failures``). So two robots never push each other: contacts between robots are counted
(``robot_contacts``, and ``deepest_robot_contact_m`` the deepest penetration of any of them) and
reported, and a sound run has none.

Stop and yield, rather than replanning on every tick, because it is what a ROS navigation stack
does with a moving obstacle in its local costmap (stop, then recover by replanning), and because
it keeps each robot's drive the single robot's drive, tick for tick, while the way is clear.

What does not depend on physics (the starts, the team's sightings and credit, the planner that
sees the other robots, the team channel, the per-robot measures) is ``TeamHouse``, which the
team in the house model (``csweep_mj.sim.team_house_model``) shares.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import mujoco
import numpy as np

from csweep_mj.core.sweep_env import TIME_EPS_S
from csweep_mj.core.team_gridworld import TeamSeats
from csweep_mj.sim.actuator_noise import ActuatorNoise
from csweep_mj.sim.house_env import (
    FAILED_DRIVES,
    Drive,
    HouseConfig,
    HouseError,
    HouseWorld,
    mark_seen,
    sight_disk,
)
from csweep_mj.sim.planner import NoPathError
from csweep_mj.sim.robot import FLOOR_GEOM
from csweep_mj.sim.scene import Scene, check_robot


class TeamError(HouseError):
    """A team the house cannot set up (too few robots, a scene without them, a bad start)."""


@dataclass(frozen=True)
class AvoidanceConfig:
    """The team's avoidance rule (module docstring).

    Attributes:
        hold_distance_m: a robot holds while it would drive towards another robot whose centre
            is closer than this (two chassis of 0.25 m touch at 0.5 m; two robots closing at
            cruise speed cover 0.12 m in a tick and brake in a few centimetres).
        hold_cone_deg: "towards": the other's centre lies within this angle of the direction of
            travel. A path that passes another robot's footprint (``footprint_margin_m``)
            keeps it outside the cone while within ``hold_distance_m``: 0.8 m > 0.9 m *
            sin(45 deg), so a plan around a robot is never held by it.
        near_gap_m: a move that would bring the chassis closer than this at their closest
            approach within ``near_horizon_s`` (the robot driving on at its commanded speed and
            heading, the other at its velocity of the last tick) holds too, so
            robots converging from the side stop short of contact, and two robots side by side
            may still drive apart or alongside.
        near_horizon_s: see ``near_gap_m``.
        yield_after_s: a robot held this long by a robot of lower index ends its decision.
        footprint_margin_m: clearance the planner keeps between chassis (another robot blocks
            the cells within two chassis radii plus this of its centre).
        min_start_separation_m: seeded starts are at least this far apart, centre to centre.
    """

    hold_distance_m: float = 0.9
    hold_cone_deg: float = 45.0
    near_gap_m: float = 0.05
    near_horizon_s: float = 0.5
    yield_after_s: float = 3.0
    footprint_margin_m: float = 0.3
    min_start_separation_m: float = 1.5


class TeamHouse(TeamSeats):
    """What the house's team worlds share, under physics (``TeamHouseWorld``) and in the house
    model (``csweep_mj.sim.team_house_model``): the starts, the team's sightings and credit, the
    planner that sees the other robots, the team channel and the per-robot measures. A mixin
    before the house world's class; the world places the robots (``_place_team``) and says
    where they stand (``robot_poses``)."""

    n_robots: int
    team_channel: bool
    avoidance: AvoidanceConfig
    chassis_radius_m: float
    """The robot's radius seen from above (its widest collision geom about its centre)."""

    def _init_team(
        self, n_robots: int, team_channel: bool, avoidance: AvoidanceConfig | None
    ) -> None:
        """The team's settings, before the house world's ``__init__`` (which reads
        ``_team_channels``).

        Raises:
            TeamError: fewer than 2 robots.
        """
        if n_robots < 2:
            raise TeamError(f"a team needs at least 2 robots, got {n_robots} (1: HouseWorld)")
        self.n_robots = n_robots
        self.team_channel = team_channel
        self._team_channels = int(team_channel)
        self.avoidance = avoidance or AvoidanceConfig()
        self.robot = 0
        """The robot whose decision is due (its observation is the last one returned)."""

    @property
    def _tick_s(self) -> float:
        """Seconds of one control period."""
        return self._substeps * self.scene.model.opt.timestep  # type: ignore[attr-defined]

    # -- who decides ---------------------------------------------------------------------------

    def robot_poses(self) -> list[tuple[float, float, float]]:
        """Every robot's planar pose now, in index order."""
        raise NotImplementedError

    def robot_xy_yaw(self) -> tuple[float, float, float]:
        """The deciding robot's planar pose now."""
        return self.robot_poses()[self.robot]

    @property
    def robot_cells(self) -> np.ndarray:
        """(N,) every robot's cell now."""
        return np.array([self.cell_of(*p[:2]) for p in self.robot_poses()], dtype=np.int64)

    def _place_team(self, starts: list[int], yaws: list[float]) -> None:
        """Puts the robots at rest on their start cells with their headings (the world's own
        motion state cleared)."""
        raise NotImplementedError

    # -- Gymnasium API ------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts a run: every robot at rest on its own seeded cell of the largest free
        component, the starts at least ``min_start_separation_m`` apart.

        Options:
            start_cells: the robots' start cells (flat indices, distinct free cells).
            start_xy_m: the robots' start positions ``[(x, y), ...]`` (alternative to
                ``start_cells``: the cells holding them).
            time_limit_s: see ``set_time_limit``.

        Raises:
            TeamError: start cells that repeat, are not free, are too close, or do not number
                ``n_robots``; or no room for the team.
        """
        super(HouseWorld, self).reset(seed=seed)
        options = options or {}
        starts = options.get("start_cells")
        if "start_xy_m" in options:
            starts = [self.cell_of(float(x), float(y)) for x, y in options["start_xy_m"]]
        starts = self._drawn_starts() if starts is None else self._checked_starts(starts)
        yaws = self.np_random.uniform(-math.pi, math.pi, self.n_robots)
        self._place_team(starts, yaws.tolist())
        n = self.n_robots
        self.robot = 0
        self._due = list(range(n))
        """Robots whose decision is due now, in the order they are asked."""
        self._statuses = ["reset"] * n
        self._goals = [-1] * n
        self.robot_detections = [0] * n
        """Events each robot detected since reset."""
        self.robot_distance_m = [0.0] * n
        """Metres each robot drove since reset."""
        self.robot_decisions = [0] * n
        """Decisions each robot took since reset."""
        self.robot_failures = [0] * n
        """Failed drives of each robot (``FAILED_DRIVES``)."""
        self.robot_collisions = [0] * n
        """Contacts of each robot with an obstacle (not another robot) that began since reset."""
        self.robot_contacts = 0
        """Contacts between two robots that began since reset (0 in a sound run)."""
        self.deepest_robot_contact_m = 0.0
        """The deepest penetration of any contact between two robots since reset."""
        self.yields = 0
        """Decisions that ended by yielding to a robot of lower index."""
        self.blocks = 0
        """Drives that gained nothing for ``stall_window_s`` while another robot held them back
        (status ``"blocked"``; a failed drive, ``"stalled"``, is one that gained nothing
        otherwise)."""
        self._seer_of_source: dict[int, int] = {}
        obs, info = self._begin_run(float(options.get("time_limit_s", math.inf)))
        self._source_of_cell: dict[int, int] = {}
        for i, location in enumerate(self.locations):
            self._source_of_cell.setdefault(location.cell, i)
        self._credit(info["detected_cells"].tolist())
        info["robot_detections"] = np.array(self.robot_detections, dtype=np.int64)
        self._noises = self._team_noise()
        return obs, info

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Gives the deciding robot its goal, then runs until a decision is due again."""
        goal = self._goal_of(action)
        k = self._due.pop(0)
        self.robot_decisions[k] += 1
        start = self._planning_cell()
        invalid = not self._mask[goal]
        self._goals[k] = start if invalid else goal
        self._begin_decision(k, start, goal, invalid)
        t0 = self.time_s
        detected: list[int] = []
        self._sight_cells, self._sight_times_s = [], []
        while not self._due and self.time_s < self.time_limit_s - TIME_EPS_S:
            self._run_team(detected)
        if not self._due:  # the time limit: the deciding robot is the first
            self._due = [0]
        self.robot = self._due[0]
        reward = self._end_decision(len(detected)) if self.time_s > t0 else 0.0
        self._mask = self._valid_goals()
        info = self._info(
            self.time_s - t0, detected, t0, invalid=invalid, status=self._statuses[self.robot]
        )
        if self.observer is not None:
            self.observer.on_step(self, info)
        return self._observation(), reward, False, self._truncated(), info

    def _begin_decision(self, k: int, start: int, goal: int, invalid: bool) -> None:
        """Robot ``k`` starts its decision: to drive from its planning cell ``start`` to
        ``goal``, or (``invalid``, or its own cell) to wait a second."""
        raise NotImplementedError

    def _run_team(self, detected: list[int]) -> None:
        """Runs the team on (at least a tick), the detections added to ``detected``, the robots
        whose decision ends then made due."""
        raise NotImplementedError

    def _drawn_starts(self) -> list[int]:
        """Seeded start cells, one per robot, far enough apart."""
        width, res = self.grid_shape[1], self.costmap.resolution_m
        apart_cells = self.avoidance.min_start_separation_m / res
        starts: list[int] = []
        for _ in range(100 * self.n_robots):
            cell = int(self.np_random.choice(self._start_cells))
            row, col = divmod(cell, width)
            if all(
                math.hypot(row - r, col - c) >= apart_cells
                for r, c in (divmod(s, width) for s in starts)
            ):
                starts.append(cell)
                if len(starts) == self.n_robots:
                    return starts
        raise TeamError(
            f"found no room for {self.n_robots} robots "
            f"{self.avoidance.min_start_separation_m:g} m apart on the free space"
        )

    def _checked_starts(self, cells: Any) -> list[int]:
        """``options["start_cells"]`` checked."""
        starts = [int(c) for c in cells]
        if len(starts) != self.n_robots:
            raise TeamError(f"{len(starts)} start cells for {self.n_robots} robots")
        if len(set(starts)) != len(starts):
            raise TeamError(f"start cells repeat: {starts}")
        n_cells = self.grid_shape[0] * self.grid_shape[1]
        for cell in starts:
            if not 0 <= cell < n_cells or self._inflated.ravel()[cell]:
                raise TeamError(f"start cell {cell} is not free")
        xy = np.array([self.costmap.cell_to_world(*divmod(c, self.grid_shape[1])) for c in starts])
        gaps = np.hypot(*(xy[:, None, :] - xy[None, :, :]).transpose(2, 0, 1))
        closest = float(np.min(gaps[np.triu_indices(len(starts), 1)]))
        if closest < 2 * self.chassis_radius_m:
            raise TeamError(
                f"start cells {starts}: two robots would overlap ({closest:.2f} m apart)"
            )
        return starts

    def _team_noise(self) -> list[ActuatorNoise | None]:
        """Each robot's drive noise (None when off), from generators spawned off ``np_random``."""
        if not self.config.actuator_noise:
            return [None] * self.n_robots
        return [self._noise_from(g) for g in self.np_random.spawn(self.n_robots)]

    def _credit(self, found: list[int]) -> None:
        """Counts each detected event (by its source's cell) for the first robot that saw it."""
        for cell in found:
            self.robot_detections[self._seer_of_source[self._source_of_cell[cell]]] += 1

    # -- what the robots see and plan on -------------------------------------------------------

    def _sight(self, second: int) -> dict[int, list[int]]:
        """Every robot's sighting now (robot by robot); notes, per source in sight, the first
        robot that sees it."""
        visits: dict[int, list[int]] = {}
        self._seer_of_source = {}
        for k, (x_m, y_m, _) in enumerate(self.robot_poses()):
            for i in self._sight_at(x_m, y_m).tolist():
                visits.setdefault(i, [second])
                self._seer_of_source.setdefault(i, k)
        return visits

    def _planning_grid(self) -> np.ndarray:
        """The inflated costmap plus the other robots' footprints.

        A footprint that would cover the deciding robot's own planning cell (the two stand
        closer than the footprint's radius) shrinks to a cell less than their distance: the
        robot then plans out along its rim, at right angles to the other, so the avoidance rule
        does not hold it.
        """
        grid = self._inflated.copy()
        width, res = self.grid_shape[1], self.costmap.resolution_m
        start_rc = np.array(divmod(self._planning_cell(), width))
        full_cells = (2 * self.chassis_radius_m + self.avoidance.footprint_margin_m) / res
        for j, cell in enumerate(self.robot_cells.tolist()):
            if j == self.robot:
                continue
            apart_cells = float(np.hypot(*(start_rc - divmod(cell, width))))
            radius_cells = min(full_cells, apart_cells - 1.0)
            if radius_cells >= 1.0:
                disc = np.zeros(grid.shape)
                mark_seen(disc, cell, 1.0, sight_disk(radius_cells))
                grid |= disc > 0
        return grid

    def _draw_extra_channels(self, obs: np.ndarray) -> None:
        super()._draw_extra_channels(obs)
        if self.team_channel:
            channel = obs[obs.shape[0] - 1]
            cells = self.robot_cells
            for j in range(self.n_robots):
                if j != self.robot:
                    channel.flat[cells[j]] = 1.0
                    if self._goals[j] >= 0:
                        channel.flat[self._goals[j]] = 1.0

    # -- measures ------------------------------------------------------------------------------

    def per_robot(self) -> list[dict[str, Any]]:
        """Each robot's share of the run so far: detections, distance, decisions, failed drives
        and obstacle collisions."""
        return [
            {
                "robot": k,
                "detections": self.robot_detections[k],
                "distance_m": self.robot_distance_m[k],
                "decisions": self.robot_decisions[k],
                "failures": self.robot_failures[k],
                "collisions": self.robot_collisions[k],
            }
            for k in range(self.n_robots)
        ]

    def _info(self, *args: Any, **kwargs: Any) -> dict[str, Any]:
        """The house's info (``HouseWorld._info``: every cell the team saw) and who decides now,
        where every robot stands and where each is heading, the events credited to each since
        reset, and the robot contacts."""
        info = super()._info(*args, **kwargs)
        info["robot"] = self.robot
        info["robot_cells"] = self.robot_cells
        info["robot_goals"] = np.array(self._goals, dtype=np.int64)
        info["robot_detections"] = np.array(self.robot_detections, dtype=np.int64)
        info["robot_contacts"] = self.robot_contacts
        return info


class TeamHouseWorld(TeamHouse, HouseWorld):
    """``n_robots`` robots sweep a house under physics (see the module docstring).

    Args:
        scene: a scene loaded with ``robots=n_robots`` (``load_scene``).
        n_robots: robots, at least 2 (one robot is ``HouseWorld``).
        config: the house settings (fresh defaults when None).
        event_instance: seed of drawn sources (scenes without declared sources).
        team_channel: add the other robots' cells and goals as a last observation channel.
        avoidance: the avoidance rule's settings (fresh defaults when None).

    Raises:
        TeamError: fewer than 2 robots, or a scene that does not hold ``n_robots``.
    """

    def __init__(
        self,
        scene: Scene,
        n_robots: int,
        config: HouseConfig | None = None,
        event_instance: int = 0,
        team_channel: bool = False,
        avoidance: AvoidanceConfig | None = None,
    ) -> None:
        self._init_team(n_robots, team_channel, avoidance)
        if len(scene.robots) != n_robots:
            raise TeamError(
                f"the scene holds {len(scene.robots)} robots, not {n_robots}: load it with "
                f"robots={n_robots}"
            )
        super().__init__(scene, config, event_instance)
        model, data = scene.model, scene.data
        self._robots = scene.robots
        self._geom_robot = np.full(model.ngeom, -1, dtype=np.int64)
        """(ngeom,) the robot each geom belongs to (-1: none)."""
        for k, robot in enumerate(self._robots):
            self._geom_robot[robot.geom_ids] = k
        self._floor_geom = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, FLOOR_GEOM)
        mujoco.mj_forward(model, data)
        self.chassis_radius_m = footprint_radius_m(scene, self._robots[0])

    def robot_xy_yaw(self) -> tuple[float, float, float]:
        """The deciding robot's planar pose now."""
        return self._robots[self.robot].pose(self.scene.data)

    def robot_poses(self) -> list[tuple[float, float, float]]:
        """Every robot's planar pose now, in index order."""
        return [r.pose(self.scene.data) for r in self._robots]

    def _place_team(self, starts: list[int], yaws: list[float]) -> None:
        """Puts every robot at rest on its start cell, the simulation reset around them, and
        clears the drives and the avoidance rule's state."""
        data, model = self.scene.data, self.scene.model
        mujoco.mj_resetData(model, data)
        width = self.grid_shape[1]
        for robot, cell, yaw in zip(self._robots, starts, yaws, strict=True):
            robot.place(data, *self.costmap.cell_to_world(*divmod(cell, width)), float(yaw))
        mujoco.mj_forward(model, data)
        n = self.n_robots
        self._drives: list[Drive | None] = [None] * n
        self._wait_until_s: list[float | None] = [None] * n
        self._wait_status = ["waited"] * n
        """How each wait ends: ``"waited"``, or the status of a drive that ended before a tick
        passed (the robot then waits one tick, ``_finish``)."""
        self._decided_at_tick = [0] * n
        self._held_by_lower_s = [0.0] * n
        self._held = [False] * n
        """Whether each robot was held back at the last tick (the avoidance rule)."""
        self._last_xys = [r.pose(data)[:2] for r in self._robots]
        self._velocities = [(0.0, 0.0)] * n
        """Each robot's velocity over the last tick (m/s, world frame)."""
        self._touching: set[tuple[int, int]] = set()
        self._obstacle_touching = [False] * n

    def _begin_decision(self, k: int, start: int, goal: int, invalid: bool) -> None:
        """Robot ``k`` plans to ``goal`` and starts to drive (or waits a second)."""
        self._decided_at_tick[k] = self._ticks
        self._held_by_lower_s[k] = 0.0
        self._drives[k] = None
        self._wait_until_s[k] = None
        waypoints = None
        if invalid or goal == start:
            self._start_wait(k, 1.0, "waited")
        else:
            try:
                waypoints = self._plan(start, goal)
            except NoPathError:
                self._start_wait(k, 1.0, "waited")
            else:
                self._drives[k] = Drive(self, self._robots[k], waypoints, self._noises[k])
        if self.observer is not None:
            xy = self.costmap.cell_to_world(*divmod(goal, self.grid_shape[1]))
            self.observer.on_decision(self.time_s, goal, xy, waypoints, robot=k)

    # -- every robot, one tick -----------------------------------------------------------------

    def _run_team(self, detected: list[int]) -> None:
        """Commands every driving robot (the avoidance rule), runs one control period of physics,
        then checks the drives, the contacts and the once-a-second sightings."""
        data = self.scene.data
        poses = [r.pose(data) for r in self._robots]
        for k, drive in enumerate(self._drives):
            if drive is None:
                continue
            if self.time_s >= drive.deadline_s - TIME_EPS_S:
                self._finish(k, "timeout")
                continue
            wheels = drive.command(poses[k])
            if wheels is None:
                self._finish(k, drive.status)
                continue
            holder = self._holder(k, poses, wheels)
            self._held[k] = holder is not None
            if holder is not None:  # no way forward: only the controller's turn, on the spot
                spin = 0.5 * (wheels[1] - wheels[0])
                wheels = (-spin, spin)
            if holder is not None and holder < k:
                self._held_by_lower_s[k] += self._tick_s
                if self._held_by_lower_s[k] >= self.avoidance.yield_after_s - TIME_EPS_S:
                    self.yields += 1
                    self._finish(k, "yielded")
                    continue
            else:
                self._held_by_lower_s[k] = 0.0
            self._robots[k].set_wheel_speeds(data, *wheels)
        if self._due:  # a decision is due before the tick: it is asked now
            return
        mujoco.mj_step(self.scene.model, data, nstep=self._substeps)
        self._ticks += 1
        poses = [r.pose(data) for r in self._robots]
        for k, pose in enumerate(poses):
            x0, y0 = self._last_xys[k]
            step_m = math.hypot(pose[0] - x0, pose[1] - y0)
            self.robot_distance_m[k] += step_m
            self.distance_m += step_m
            self._velocities[k] = ((pose[0] - x0) / self._tick_s, (pose[1] - y0) / self._tick_s)
            self._last_xys[k] = pose[:2]
            if self.observer is not None:
                self.observer.on_tick(self.time_s, pose, robot=k)
        self._count_contacts()
        for k, drive in enumerate(self._drives):
            if drive is not None:
                ended = drive.after_tick(poses[k])
                if ended == "stalled" and self._held[k]:  # held by a robot, not stuck
                    self.blocks += 1
                    ended = "blocked"
                if ended is not None:
                    self._finish(k, ended)
            elif (until := self._wait_until_s[k]) is not None and self.time_s >= until - TIME_EPS_S:
                self._finish(k, self._wait_status[k])
        second = self._ticks // self._ticks_per_s
        if second > self._event_second:
            for robot in self._robots:
                check_robot(self.scene, robot)
            self._event_second = second
            found = self.events.advance_visits(self._sight(second), second)
            self._credit(found)
            detected.extend(found)

    def _start_wait(self, k: int, seconds: float, status: str) -> None:
        """Robot ``k`` stands still ``seconds``; its decision then ends with ``status``."""
        self._robots[k].set_wheel_speeds(self.scene.data, 0.0, 0.0)
        self._wait_until_s[k] = min(self.time_s + seconds, self.time_limit_s)
        self._wait_status[k] = status

    def _finish(self, k: int, status: str) -> None:
        """Robot ``k``'s decision ends with ``status``: it stops and its next decision is due
        (a drive that ends before a tick has passed since its decision waits one control period
        first, so that a decision always takes time)."""
        self._robots[k].set_wheel_speeds(self.scene.data, 0.0, 0.0)
        self._drives[k] = None
        if self._ticks == self._decided_at_tick[k] and self._wait_until_s[k] is None:
            self._start_wait(k, self._tick_s, status)
            return
        if status in FAILED_DRIVES:
            self.failures += 1
            self.robot_failures[k] += 1
        self._statuses[k] = status
        self._wait_until_s[k] = None
        self._due.append(k)

    def _holder(
        self, k: int, poses: list[tuple[float, float, float]], wheels: tuple[float, float]
    ) -> int | None:
        """The lowest-index robot that holds robot ``k`` back (the avoidance rule), or None."""
        speed_mps = 0.5 * (wheels[0] + wheels[1]) * self._robots[k].wheel_radius_m
        if abs(speed_mps) < 1e-9:  # turning on the spot
            return None
        x_m, y_m, yaw = poses[k]
        rule = self.avoidance
        heading = yaw if speed_mps > 0 else yaw + math.pi
        near_m = 2 * self.chassis_radius_m + rule.near_gap_m
        for j, (xj, yj, _) in enumerate(poses):
            dx_m, dy_m = xj - x_m, yj - y_m
            if j == k or math.hypot(dx_m, dy_m) >= rule.hold_distance_m:
                continue
            off = math.atan2(dy_m, dx_m) - heading
            off_deg = abs(math.degrees(math.atan2(math.sin(off), math.cos(off))))
            # the closest approach within the horizon, robot k driving on as commanded and
            # the other as it drove the last tick
            vx, vy = self._velocities[j]
            dvx, dvy = vx - speed_mps * math.cos(yaw), vy - speed_mps * math.sin(yaw)
            closing = dx_m * dvx + dy_m * dvy
            t_s = (
                0.0
                if closing >= 0
                else min(-closing / (dvx * dvx + dvy * dvy), rule.near_horizon_s)
            )
            closest_m = math.hypot(dx_m + dvx * t_s, dy_m + dvy * t_s)
            if off_deg <= rule.hold_cone_deg or (closing < 0 and closest_m < near_m):
                return j
        return None

    def _count_contacts(self) -> None:
        """Counts the contacts that began in the last tick: robot against robot (and the
        deepest penetration), and each robot against an obstacle."""
        data = self.scene.data
        pairs: set[tuple[int, int]] = set()
        touching = [False] * self.n_robots
        for (g1, g2), dist in zip(
            data.contact.geom[: data.ncon].tolist(),
            data.contact.dist[: data.ncon].tolist(),
            strict=True,
        ):
            r1, r2 = int(self._geom_robot[g1]), int(self._geom_robot[g2])
            if r1 >= 0 and r2 >= 0 and r1 != r2:
                pairs.add((min(r1, r2), max(r1, r2)))
                self.deepest_robot_contact_m = max(self.deepest_robot_contact_m, -dist)
            elif (r1 >= 0) != (r2 >= 0) and self._floor_geom not in (g1, g2):
                touching[max(r1, r2)] = True
        self.robot_contacts += len(pairs - self._touching)
        self._touching = pairs
        for k, now in enumerate(touching):
            if now and not self._obstacle_touching[k]:
                self.robot_collisions[k] += 1
                self.collisions += 1
        self._obstacle_touching = touching


def physics_world(
    scene: Scene, house: HouseConfig, event_instance: int, robots: int, team_channel: bool
) -> HouseWorld:
    """The house under physics for ``robots`` robots: ``HouseWorld`` for one, else a
    ``TeamHouseWorld`` (``scene`` loaded with as many)."""
    if robots == 1:
        return HouseWorld(scene, house, event_instance=event_instance)
    return TeamHouseWorld(scene, robots, house, event_instance, team_channel=team_channel)


def footprint_radius_m(scene: Scene, robot: Any) -> float:
    """The radius, about the robot's centre, of the disc holding its collision geoms seen from
    above (after ``mj_forward``)."""
    model, data = scene.model, scene.data
    x_m, y_m, _ = robot.pose(data)
    radius = 0.0
    for g in robot.geom_ids.tolist():
        if model.geom_contype[g] == 0 and model.geom_conaffinity[g] == 0:
            continue
        gx, gy = data.geom_xpos[g, :2]
        radius = max(radius, math.hypot(gx - x_m, gy - y_m) + float(model.geom_size[g, 0]))
    return radius
