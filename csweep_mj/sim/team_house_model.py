"""A team in the fast model of the house, for training (beyond the paper).

``TeamHouseModelWorld`` is to ``TeamHouseWorld`` (``csweep_mj.sim.team_house``) what
``HouseModelWorld`` is to ``HouseWorld``: the same team contract (a robot index per step, one
event field and one clock, an event credited to the first robot that sees its source,
asynchronous decisions, the team channel), the same starts, the same planner that sees the other
robots' footprints, and each robot's drive modelled kinematically as the single robot's is in
the model (``KinematicDrive``: the fitted drive time, each robot's own actuator-noise draws).
The cubicle is drawn anew at every reset as in the model.

What the model leaves out: robots pass through each other. The planner keeps every plan clear
of the other robots where they stand when it plans, but nothing holds or yields on the way, so
the model has no ``"yielded"`` or ``"blocked"`` decisions and no contacts (``yields``,
``blocks`` and ``robot_contacts`` stay 0). What that costs a policy is measured under physics,
in the team world, by the policy's own check (``csweep_mj.sim.house_training``).

Time runs from one decision's end to the next: between them, every robot is seen where its
drive puts it at each whole second, so a step costs as many sightings as it has seconds,
whatever the control rate. Recording a team in the model is refused (record it under physics).

Branching (``snapshot``/``restore``) saves the team's state with the model's.
"""

from __future__ import annotations

import copy
from dataclasses import dataclass
from typing import Any

import numpy as np

from csweep_mj.sim.house_env import HouseConfig, HouseWorld
from csweep_mj.sim.house_model import HouseModelWorld, KinematicDrive, ModelConfig, PathGeometry
from csweep_mj.sim.planner import NoPathError
from csweep_mj.sim.scene import Scene
from csweep_mj.sim.team_house import AvoidanceConfig, TeamError, TeamHouse, footprint_radius_m

Pose = tuple[float, float, float]


@dataclass(frozen=True)
class _Standing:
    """A robot standing still for ``ticks`` control periods (a wait, or no path)."""

    pose: Pose
    ticks: int
    status: str = "waited"
    distance_m: float = 0.0

    def pose_at(self, tick: int) -> Pose:
        """Where it stands (at every tick)."""
        return self.pose


@dataclass(frozen=True)
class _Trip:
    """A robot's current decision: its motion from ``start_tick`` on."""

    start_tick: int
    motion: KinematicDrive | _Standing

    @property
    def end_tick(self) -> int:
        """The tick at which the decision ends."""
        return self.start_tick + self.motion.ticks

    def pose_at_tick(self, tick: int) -> Pose:
        """The robot's pose at world tick ``tick`` (within the trip)."""
        return self.motion.pose_at(tick - self.start_tick)


_TEAM_STATE = (
    "_poses",
    "_trips",
    "_due",
    "robot",
    "_goals",
    "_statuses",
    "_seer_of_source",
    "robot_detections",
    "robot_distance_m",
    "robot_decisions",
    "robot_failures",
    "_noises",
)
"""The team's part of a run's state (``snapshot``)."""


class TeamHouseModelWorld(TeamHouse, HouseModelWorld):
    """``n_robots`` robots sweep the house model (see the module docstring).

    Args:
        scene: a loaded scene with its one robot (the model moves the team itself); the world
            owns it from now on.
        n_robots: robots, at least 2 (one robot is ``HouseModelWorld``).
        config: the house settings (fresh defaults when None).
        event_instance: seed of drawn sources (scenes without declared sources).
        model: the model's settings (fresh defaults when None).
        team_channel: add the other robots' cells and goals as a last observation channel.
        avoidance: the team's settings (the planner's footprint margin and the starts'
            separation are used; fresh defaults when None).

    Raises:
        TeamError: fewer than 2 robots.
        HouseError: the cubicle is to be randomised in a scene without one.
    """

    def __init__(
        self,
        scene: Scene,
        n_robots: int,
        config: HouseConfig | None = None,
        event_instance: int = 0,
        model: ModelConfig | None = None,
        team_channel: bool = False,
        avoidance: AvoidanceConfig | None = None,
    ) -> None:
        self._init_team(n_robots, team_channel, avoidance)
        super().__init__(scene, config, event_instance, model)
        self.chassis_radius_m = footprint_radius_m(scene, scene.robot)
        self._poses: list[Pose] = [self._pose] * n_robots

    @property
    def draws_own_start(self) -> bool:
        """A team draws its own distinct starts (``core.world``)."""
        return True

    def robot_poses(self) -> list[Pose]:
        """Every robot's planar pose now (the model's own), in index order."""
        return list(self._poses)

    def _place_team(self, starts: list[int], yaws: list[float]) -> None:
        width = self.grid_shape[1]
        self._poses = [
            (*self.costmap.cell_to_world(*divmod(cell, width)), float(yaw))
            for cell, yaw in zip(starts, yaws, strict=True)
        ]
        self._last_xy = self._poses[0][:2]  # part of the model's snapshot
        self._trips: list[_Trip | None] = [None] * self.n_robots

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts a run as ``TeamHouseWorld.reset`` does, the cubicle first drawn anew when
        ``CubicleDraws.randomize`` (from the seeded generator, before the starts).

        Raises:
            TeamError: a recording observer is attached (record a team under physics), or the
                starts ``TeamHouse.reset`` refuses.
        """
        if self.observer is not None:
            raise TeamError("a team in the house model is not recorded (record it under physics)")
        if self.model_config.cubicle.randomize:
            super(HouseWorld, self).reset(seed=seed)  # seeds np_random (SweepEnv, gym.Env)
            self._draw_cubicle(self.np_random)
            seed = None  # already seeded: the team's reset goes on from the same stream
        return TeamHouse.reset(self, seed=seed, options=options)

    # -- one robot's decision, then the team until the next is due ------------------------------

    def _begin_decision(self, k: int, start: int, goal: int, invalid: bool) -> None:
        """Robot ``k``'s trip: the kinematic drive to ``goal``, or a second where it stands
        (a wait, or a goal it cannot reach)."""
        motion = None
        if not invalid and goal != start:
            try:
                path = PathGeometry.of(self._plan(start, goal), self._poses[k][2])
            except NoPathError:
                path = None
            if path is not None and path.lengths_m.size:
                motion = self._kinematic_drive(path, self._noises[k])
        if motion is None:
            motion = _Standing(self._poses[k], self._ticks_left(round(self._ticks_per_s)))
        self._trips[k] = _Trip(self._ticks, motion)

    def _run_team(self, detected: list[int]) -> None:
        """Runs to the end of the next decision to end: every robot seen where its drive puts
        it at each whole second on the way (the events run then), and the robots whose
        decision ends then made due, in index order."""
        trips = [trip for trip in self._trips if trip is not None]
        end = min(trip.end_tick for trip in trips)
        tps = self._ticks_per_s
        for second in range(self._ticks // tps + 1, end // tps + 1):
            self._move_to(second * tps)
            before = len(detected)
            self._sight_if_due(detected)
            self._credit(detected[before:])
        self._move_to(end)
        for k, trip in enumerate(self._trips):
            if trip is not None and trip.end_tick == end:
                self._trips[k] = None
                self.robot_distance_m[k] += trip.motion.distance_m
                self.distance_m += trip.motion.distance_m
                if trip.motion.status == "stopped":
                    self.failures += 1
                    self.robot_failures[k] += 1
                self._statuses[k] = trip.motion.status
                self._due.append(k)

    def _move_to(self, tick: int) -> None:
        """The clock at ``tick``, every robot where its drive puts it then."""
        self._ticks = tick
        self._poses = [
            pose if trip is None else trip.pose_at_tick(tick)
            for pose, trip in zip(self._poses, self._trips, strict=True)
        ]

    # -- branching ------------------------------------------------------------------------------

    def snapshot(self) -> tuple[Any, dict[str, Any]]:
        """The run's whole state now (the model's and the team's), for ``restore``."""
        return super().snapshot(), copy.deepcopy({n: getattr(self, n) for n in _TEAM_STATE})

    def restore(self, snapshot: tuple[Any, dict[str, Any]]) -> None:
        """Puts back a state ``snapshot`` took (it can be restored again afterwards)."""
        model_state, team_state = snapshot
        super().restore(model_state)
        for name, value in copy.deepcopy(team_state).items():
            setattr(self, name, value)


def model_world(
    scene: Scene,
    house: HouseConfig,
    event_instance: int,
    model: ModelConfig,
    robots: int,
    team_channel: bool,
) -> HouseModelWorld:
    """The house model for ``robots`` robots: ``HouseModelWorld`` for one, else a
    ``TeamHouseModelWorld``."""
    if robots == 1:
        return HouseModelWorld(scene, house, event_instance, model)
    return TeamHouseModelWorld(scene, robots, house, event_instance, model, team_channel)
