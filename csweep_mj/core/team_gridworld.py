"""Several robots sweep one gridworld (beyond the paper; Ahmadi and Stone's multi-robot setting).

``TeamGridWorld`` is the gridworld with ``N >= 2`` robots. One run still has one event field
and one clock: an event counts once, for the first robot that sees it (within a second, robots
look in index order, and no two share a cell). Each robot's decision lasts as long as its own
drive, so decisions are asynchronous, as SMDP options of different lengths are.

The contract is the world contract (``core.world``) with a robot index:

* ``step(action)`` gives the goal of the robot whose decision is due (``info["robot"]`` of the
  previous step or reset), then runs the world until a robot's decision is due again, and
  returns that robot's observation. When several decisions are due at one second they are
  asked for one after another, robot by robot, with no time passing in between.
* The observation's robot channel holds the deciding robot's cell; with ``team_channel``
  (beyond the paper) a last channel holds the other robots' cells and their goals.
* ``info["action_mask"]`` is every free cell; with ``team_exclusion`` (beyond the paper, the
  rule team ADT-greedy keeps for itself) it leaves out the cells the other robots stand on or
  drive to, the deciding robot's own cell always valid (to stay is a choice), and a goal outside
  it is invalid as any other invalid goal is.
* The infos list everything the team saw since the previous step (every robot's sightings and
  detections), so a shared model stays whole, plus ``robot`` (who decides now), ``robot_cells``
  (N,) and ``robot_goals`` (N,) (-1: no goal yet).
* The reward is the paper's telescoping reward over the team: ``phi_n`` the team's detections
  and ``t_n`` the time at each step that lets time pass (a step with no time passing gives 0
  and is not counted), so its average is again detections per second, the team's.

Moving: every second each robot enters the next cell of its shortest path, unless a robot
stands there at the start of that second or a robot of lower index enters it in that second;
then it waits a second where it is (and sees its cell again). Lower indices have the right of
way: a robot met head-on by a robot of lower index (each drives into the other's cell) steps
aside instead, to its first free 4-neighbour that no robot holds or enters, and plans again from
there (in a dead end it backs away, the other following). A robot kept waiting ``MAX_BLOCKED_S``
seconds in a row ends its decision where it stands and chooses again (the rule of last resort,
for a robot that cannot step aside). So no two robots ever share a cell. Start cells are
distinct, drawn from the reset seed (or ``options["start_cells"]``).

Binomial and periodic events only (the person process follows one robot).
"""

from __future__ import annotations

from typing import Any

import numpy as np

from csweep_mj.core.events import EventKind, EventSpec
from csweep_mj.core.grid_map import GridMap
from csweep_mj.core.gridworld import GridBase, GridWorldConfig

MAX_BLOCKED_S = 3
"""Seconds a robot waits for a cell another robot holds before its decision ends there."""
TEAM_CHANNEL = 3
"""The channel of the other robots' cells and goals (``team_channel``)."""


class TeamSeats:
    """What every team world shares: the observation from any robot's seat (a mixin before the
    world's class, whose ``_observation`` it calls)."""

    robot: int
    """The robot whose decision is due."""

    def observation_of(self, k: int) -> np.ndarray:
        """The observation from robot ``k``'s seat (its cell in the robot channel, the others in
        the team channel), whoever decides now."""
        deciding, self.robot = self.robot, k
        try:
            return self._observation()  # type: ignore[attr-defined]
        finally:
            self.robot = deciding


class TeamError(ValueError):
    """A team that cannot be set up (too few robots or cells, person events, a bad start)."""


class TeamGridWorld(TeamSeats, GridBase):
    """``n_robots`` robots sweep a gridworld (see the module docstring).

    Args:
        grid_map: the static map.
        events: the event instance (binomial or periodic).
        n_robots: robots, at least 2 (one robot is ``GridWorld``).
        config: other settings (fresh defaults when None).
        team_channel: add the other robots' cells and goals as a last observation channel.
        team_exclusion: leave the other robots' cells and goals out of the valid goals.

    Raises:
        TeamError: fewer than 2 robots, more robots than free cells, or person events.
    """

    metadata = {"render_modes": []}  # noqa: RUF012 (Gymnasium's convention)

    def __init__(
        self,
        grid_map: GridMap,
        events: EventSpec,
        n_robots: int,
        config: GridWorldConfig | None = None,
        team_channel: bool = False,
        team_exclusion: bool = False,
    ) -> None:
        if n_robots < 2:
            raise TeamError(f"a team needs at least 2 robots, got {n_robots} (1: GridWorld)")
        if events.kind is EventKind.PERSON:
            raise TeamError("a team sweeps binomial or periodic events (not person events)")
        self.n_robots = n_robots
        self.team_channel = team_channel
        self.team_exclusion = team_exclusion
        self._init_grid(grid_map, events, config or GridWorldConfig(), 4 if team_channel else 3)
        if n_robots > self._free.size:
            raise TeamError(f"{n_robots} robots do not fit in {self._free.size} free cells")
        self._loc_index = {loc.cell: i for i, loc in enumerate(self.locations)}
        self._reset_state(list(self._free[:n_robots]), np.inf)

    # -- world interface ----------------------------------------------------------------------

    @property
    def robot_cell(self) -> int:
        """The deciding robot's cell."""
        return int(self._cells[self.robot])

    @property
    def robot_cells(self) -> np.ndarray:
        """(N,) every robot's cell (a copy)."""
        return np.array(self._cells, dtype=np.int64)

    # -- Gymnasium API ------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts a run: no pending events, each robot on its own start cell.

        Options:
            start_cells: the robots' start cells, distinct free cells (default: drawn from the
                seed).
            time_limit_s: see ``set_time_limit`` (default: none).
        """
        super().reset(seed=seed)
        options = options or {}
        starts = options.get("start_cells")
        if starts is None:
            starts = self.np_random.choice(self._free, self.n_robots, replace=False).tolist()
        starts = [int(c) for c in starts]
        if len(starts) != self.n_robots:
            raise TeamError(f"{len(starts)} start cells for {self.n_robots} robots")
        if len(set(starts)) != len(starts):
            raise TeamError(f"start cells repeat: {starts}")
        for cell in starts:
            if not (0 <= cell < self._mask.size and self._mask[cell]):
                raise TeamError(f"start cell {cell} is not a free cell")
        self._reset_state(starts, float(options.get("time_limit_s", np.inf)))
        cells = np.array(starts, dtype=np.int64)
        return self._observation(), self._info(cells, np.zeros(cells.size), [], 0, False)

    def _reset_state(self, starts: list[int], time_limit_s: float) -> None:
        self._reset_sweep(time_limit_s)
        self._t = 0
        self._cells = list(starts)
        self._paths_left: list[list[int]] = [[] for _ in starts]
        self._goals = [-1] * len(starts)
        self._blocked_s = [0] * len(starts)
        self._due = list(range(len(starts)))
        """Robots whose decision is due now, in the order they are asked."""
        self.robot = 0
        """The robot whose decision is due (its observation is the last one returned)."""
        self.robot_detections = [0] * len(starts)
        """Events each robot detected since reset."""
        self.robot_distance_cells = [0] * len(starts)
        """Cells each robot moved since reset."""
        self.robot_decisions = [0] * len(starts)
        """Decisions each robot took since reset."""
        for cell in starts:
            self._last_seen.flat[cell] = 0.0
        self.events = self._new_event_field()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Gives the deciding robot its goal, then runs until a decision is due again."""
        goal = self._goal_of(action)
        invalid = not self._goal_mask()[goal]
        k = self._due.pop(0)
        self.robot_decisions[k] += 1
        here = self._cells[k]
        self._goals[k] = here if invalid else goal
        self._paths_left[k] = self._paths.path(here, self._goals[k]).tolist()
        self._blocked_s[k] = 0
        t0 = self._t
        seen: dict[int, float] = {}
        detected: list[int] = []
        while not self._due and self._t < self.time_limit_s:
            self._advance_second(seen, detected)
        if not self._due:  # the time limit: the deciding robot is the lowest that is driving
            self._due = [0]
        self.robot = self._due[0]
        reward = 0.0
        if self._t > t0:
            reward = self._end_decision(len(detected))
        cells = np.array(list(seen), dtype=np.int64)
        times = np.array([seen[c] for c in seen], dtype=np.float64)
        info = self._info(cells, times, detected, self._t - t0, invalid)
        return self._observation(), reward, False, self._truncated(), info

    def _advance_second(self, seen: dict[int, float], detected: list[int]) -> None:
        """Moves every robot one second (the module docstring's rule) and looks."""
        t = self._t + 1
        standing = set(self._cells)
        entered: set[int] = set()
        for k in range(self.n_robots):
            path = self._paths_left[k]
            if not path:
                continue
            nxt = path[0]
            free = nxt == self._cells[k] or (nxt not in standing and nxt not in entered)
            if free:
                self._move(k, nxt)
                path.pop(0)
                self._blocked_s[k] = 0
            else:
                aside = self._aside_cell(k, nxt, standing | entered)
                if aside is not None:  # head-on with a robot of lower index: give way
                    self._move(k, aside)
                    self._paths_left[k] = self._paths.path(aside, self._goals[k]).tolist()
                self._blocked_s[k] += 1
            entered.add(self._cells[k])
        visits = {self._loc_index[c]: [t] for c in self._cells if c in self._loc_index}
        found = self.events.advance_visits(visits, t)
        for cell in found:  # no two robots share a cell: the one there found it
            self.robot_detections[self._cells.index(cell)] += 1
        detected += found
        for k, cell in enumerate(self._cells):
            self._last_seen.flat[cell] = float(t)
            seen.pop(cell, None)
            seen[cell] = float(t)
            if not self._paths_left[k] or self._blocked_s[k] >= MAX_BLOCKED_S:
                self._paths_left[k] = []
                self._due.append(k)
        self._t = t

    def per_robot(self) -> list[dict[str, int]]:
        """Each robot's share of the run so far: its detections, distance (cells moved) and
        decisions."""
        return [
            {"robot": k, "detections": d, "distance_cells": m, "decisions": n}
            for k, (d, m, n) in enumerate(
                zip(
                    self.robot_detections,
                    self.robot_distance_cells,
                    self.robot_decisions,
                    strict=True,
                )
            )
        ]

    def _move(self, k: int, cell: int) -> None:
        self.robot_distance_cells[k] += int(cell != self._cells[k])
        self._cells[k] = cell

    def _aside_cell(self, k: int, blocked_by: int, taken: set[int]) -> int | None:
        """Where robot ``k`` steps aside, or None: only when the robot on ``blocked_by`` has a
        lower index and drives into ``k``'s cell (head-on), to the first free 4-neighbour that
        no robot holds and that robot does not drive into."""
        j = self._cells.index(blocked_by) if blocked_by in self._cells else -1
        if not 0 <= j < k or self._paths_left[j][:1] != [self._cells[k]]:
            return None
        for cell in self._neighbours[self._cells[k]]:
            if cell >= 0 and int(cell) not in taken:
                return int(cell)
        return None

    def _goal_mask(self) -> np.ndarray:
        """(H*W,) bool the deciding robot's valid goals (the module docstring): the free cells
        themselves (not to be written) without ``team_exclusion``, else a fresh array."""
        if not self.team_exclusion:
            return self._mask
        mask = self._mask.copy()
        others = [j for j in range(self.n_robots) if j != self.robot]
        mask[[self._cells[j] for j in others]] = False
        mask[[self._goals[j] for j in others if self._goals[j] >= 0]] = False
        mask[self._cells[self.robot]] = True
        return mask

    def _draw_extra_channels(self, obs: np.ndarray) -> None:
        if self.team_channel:
            others = [j for j in range(self.n_robots) if j != self.robot]
            for j in others:
                obs[TEAM_CHANNEL].flat[self._cells[j]] = 1.0
                if self._goals[j] >= 0:
                    obs[TEAM_CHANNEL].flat[self._goals[j]] = 1.0

    def _info(self, *args: Any) -> dict[str, Any]:
        """The grid's info (``GridBase._info``: every cell the team saw) and who decides now,
        where every robot stands and where each is heading, and the events credited to each
        since reset."""
        info = super()._info(*args)  # its action_mask: a copy of the free cells
        if self.team_exclusion:
            info["action_mask"] = self._goal_mask()
        info["robot"] = self.robot
        info["robot_cells"] = self.robot_cells
        info["robot_goals"] = np.array(self._goals, dtype=np.int64)
        info["robot_detections"] = np.array(self.robot_detections, dtype=np.int64)
        return info
