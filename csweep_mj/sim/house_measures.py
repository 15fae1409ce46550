"""What a house run gives beyond DPS and ADT: per-source counts and where the goals went.

The paper's furniture experiment (section V-C) asks whether a policy *follows the cubicle*: its
Figure 4 shows the paths, and two numbers say the same in a table:

* ``source_results``: each event source's events and detections in the measured window, so
  that the cubicle's source and the fixed ones can be told apart;
* ``GoalTally``: the share of the window's decisions whose goal lies within ``radius_m``
  (3 m) of the cubicle's centre (``goals_near_cubicle``).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from csweep_mj.core.evaluation import RunMeasure
from csweep_mj.core.world import Agent
from csweep_mj.sim.house_env import HouseWorld
from csweep_mj.sim.scene import cubicle_pose, event_sources
from csweep_mj.sim.team_house import TeamHouse

NEAR_CUBICLE_M = 3.0
"""A goal this close to the cubicle's centre counts in ``goals_near_cubicle``."""


def source_results(world: HouseWorld) -> list[dict[str, Any]]:
    """One object per event source of the run (after it ended), in the scene's order.

    Each has ``name, x_m, y_m, on_cubicle``, ``period_s`` (periodic) or ``rate_per_s``
    (random), and the measured window's ``events`` and ``detections``. Sources drawn per seed
    (a scene that declares none) are named ``drawn_<i>``; two sources in one costmap cell share
    their counts.
    """
    declared = event_sources(world.scene)
    metrics = world.metrics
    rows = []
    for i, location in enumerate(world.locations):
        x_m, y_m = (float(v) for v in world.source_positions_m[i])
        source = declared[i] if declared else None
        row: dict[str, Any] = {
            "name": source.name if source is not None else f"drawn_{i}",
            "x_m": x_m,
            "y_m": y_m,
            "on_cubicle": bool(source is not None and source.on_cubicle),
        }
        if location.period_s:
            row["period_s"] = float(location.period_s)
        else:
            row["rate_per_s"] = float(location.rate_per_s)
        row["events"] = int(metrics.occurred_at[location.cell])
        row["detections"] = int(metrics.detected_at[location.cell])
        rows.append(row)
    return rows


class GoalTally:
    """Wraps an agent and notes, per decision, its time and whether its goal was near the cubicle.

    Args:
        agent: the agent that decides.
        world: the house world it acts in.
        radius_m: "near" is within this distance of the cubicle's centre.
    """

    def __init__(self, agent: Agent, world: HouseWorld, radius_m: float = NEAR_CUBICLE_M) -> None:
        self.agent = agent
        self.name = agent.name
        self._world = world
        self._radius_m = radius_m
        self._times_s: list[float] = []
        self._near: list[bool] = []

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Starts a run (forgets the previous run's decisions)."""
        self._times_s, self._near = [], []
        self.agent.reset(obs, info)

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The agent's goal, noted."""
        action = self.agent.act(obs, info)
        self._times_s.append(self._world.time_s)
        self._near.append(self._is_near_cubicle(action))
        return action

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Passes the outcome on."""
        self.agent.observe(action, reward, obs, info)

    def _is_near_cubicle(self, action: int) -> bool:
        pose = cubicle_pose(self._world.scene)
        if pose is None:
            return False
        row, col = divmod(int(action), self._world.grid_shape[1])
        x_m, y_m = self._world.costmap.cell_to_world(row, col)
        return math.hypot(x_m - pose.x_m, y_m - pose.y_m) <= self._radius_m

    def fraction_near(self, from_s: float) -> float | None:
        """Share of the decisions taken at or after ``from_s`` with a goal near the cubicle
        (None when the scene has no cubicle or no decision was taken)."""
        if cubicle_pose(self._world.scene) is None:
            return None
        near = [n for t, n in zip(self._times_s, self._near, strict=True) if t >= from_s]
        return sum(near) / len(near) if near else None


def run_fields(world: HouseWorld, tally: GoalTally, measure: RunMeasure) -> dict[str, Any]:
    """A finished house run's result: the measure, distance, failures, collisions, the sources
    (``source_results``) and ``goals_near_cubicle`` (``GoalTally.fraction_near``).

    A team's (``TeamHouseWorld``, or ``TeamHouseModelWorld`` in the model) adds ``robots``,
    ``per_robot`` (each robot's detections, distance, decisions, failures and collisions; the
    fields above are the team's), ``robot_contacts`` and ``deepest_robot_contact_m`` (contacts
    between robots) and ``yields`` and ``blocks`` (decisions ended by the avoidance rule:
    yielding to a robot of lower index, or held back by one for the stall window; all 0 in the
    model, where robots pass through each other).
    """
    fields = {
        **measure.as_dict(),
        "distance_m": world.distance_m,
        "failures": world.failures,
        "collisions": world.collisions,
        "sources": source_results(world),
        "goals_near_cubicle": tally.fraction_near(world.metrics.start_s),
    }
    if isinstance(world, TeamHouse):
        fields.update(
            robots=world.n_robots,
            per_robot=world.per_robot(),
            robot_contacts=world.robot_contacts,
            deepest_robot_contact_m=world.deepest_robot_contact_m,
            yields=world.yields,
            blocks=world.blocks,
        )
    return fields
