"""The gridworld continual-area-sweeping Semi-MDP (paper sections IV-A, IV-B and V-A)."""

from __future__ import annotations

from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
from gymnasium import spaces

from csweep_mj.core.events import (
    N_LOCATIONS,
    EventField,
    EventKind,
    EventSpec,
    PersonStep,
    dps_upper_bound,
    draw_locations,
)
from csweep_mj.core.grid_map import MOVES_4, GridMap, GridPathTable, ShortestPaths, load_grid_map
from csweep_mj.core.sweep_env import SweepEnv, uncertainty_channel
from csweep_mj.paths import GRIDS_DIR

DEFAULT_MAP = GRIDS_DIR / "house20.txt"
PERSON_CHANNEL = 3
RGB_CELL_PX = 16
"""Edge of a cell in pixels in the ``rgb_array`` rendering."""


@dataclass(frozen=True)
class GridWorldConfig:
    """Settings of the gridworld that are not part of the event instance.

    Attributes:
        alpha_per_s: rate in ``exp(-alpha * t_d)`` of the uncertainty channel (a typical
            location's event rate: the paper's 1/10 to 1/50 per second average about 1/20).
        person_channel: add the person's cell as a fourth observation channel (person events).
        adt_missed: how ADT counts an event that vanished undetected: "now" (the paper's
            definition) or "vanished" (up to its vanishing; ``core.metrics``).
    """

    alpha_per_s: float = 0.05
    person_channel: bool = False
    adt_missed: str = "now"


class GridBase(SweepEnv):
    """What every gridworld shares, one robot or a team: the map, its paths and event places,
    the spaces, the clock and the event field of a run (``GridWorld``, ``TeamGridWorld``)."""

    _t: int

    def _init_grid(
        self, grid_map: GridMap, events: EventSpec, config: GridWorldConfig, channels: int
    ) -> None:
        """Sets up the map, its paths, the instance's event places and the spaces."""
        self.grid_map = grid_map
        self.event_spec = events
        self.config = config
        self.adt_missed = config.adt_missed
        height, width = grid_map.shape
        self._free = grid_map.free_cells
        self._free.setflags(write=False)
        self._paths = ShortestPaths.of_grid(grid_map)
        self._neighbours = neighbour_table(grid_map.blocked)
        self.locations = draw_locations(events, self._free)
        self.dps_upper_bound = dps_upper_bound(events, self.locations)
        self._mask = (~grid_map.blocked).ravel()
        self._mask.setflags(write=False)
        self.observation_space = spaces.Box(0.0, 1.0, (channels, height, width), np.float32)
        self.action_space = spaces.Discrete(height * width)
        self._set_obstacles(grid_map.blocked)

    def _new_event_field(self) -> EventField:
        """The event field of a new run, drawing from the run's generator."""
        return EventField(
            self.event_spec,
            self.locations,
            self._neighbours,
            self._free,
            self.np_random,
            self.metrics,
        )

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(H, W)."""
        return self.grid_map.shape

    @property
    def free_cells(self) -> np.ndarray:
        """(n_free,) int64 flat indices of the free cells."""
        return self._free

    @property
    def time_s(self) -> float:
        """Seconds since reset."""
        return float(self._t)

    @property
    def alpha_per_s(self) -> float:
        """Rate of the uncertainty channel."""
        return self.config.alpha_per_s

    @property
    def shortest_paths(self) -> ShortestPaths:
        """The map's precomputed shortest paths."""
        return self._paths

    def path_table(self, src_cell: int) -> GridPathTable:
        """Shortest paths from ``src_cell`` to every free cell."""
        return self._paths.table(src_cell)

    def _info(
        self,
        seen: np.ndarray,
        seen_times: np.ndarray,
        detected: list[int],
        duration_s: float,
        invalid: bool,
    ) -> dict[str, Any]:
        """The step's info: the robot senses exactly the cells it enters, so each cell entered
        is both a seen cell and a sighting."""
        return self._sweep_info(
            duration_s=duration_s,
            seen_cells=seen,
            seen_times_s=seen_times,
            sight_cells=seen,
            sight_times_s=seen_times,
            detected=detected,
            invalid=invalid,
        )


class GridWorld(GridBase):
    """A robot sweeps a 2D grid for events whose places and rates it does not know.

    ## Action
    ``Discrete(H * W)``: the flat index of the goal cell. The robot follows a shortest
    4-connected path at one cell per second and detects every pending event in every cell it
    enters, the goal included. Choosing its own cell waits one second there. A wall cell is not a
    valid goal (``info["action_mask"]``); if given, the robot waits one second and
    ``info["invalid_action"]`` is True.

    ## Observation
    ``Box(0, 1, (C, H, W), float32)``: obstacles, robot one-hot, ``exp(-alpha * t_d)`` with
    ``t_d`` the seconds since each cell was last seen (0 for never seen), and with
    ``person_channel`` the person's cell one-hot.

    ## Reward
    The telescoping reward of the paper's Proposition with ``phi_n`` = detections since reset
    and ``t_n`` = seconds since reset, so the average reward tends to detections per second.
    ``info["detections"]`` and ``info["duration_s"]`` give the SMDP pieces directly.

    ## Episode
    Continual: never terminates. ``set_time_limit`` truncates at a time in seconds (the last
    step is cut short there, the robot stopping midway).

    Args:
        grid_map: the static map.
        events: the event instance.
        config: other settings (fresh defaults when None).
        render_mode: "ansi", "rgb_array" or None (``render``).
    """

    metadata = {"render_modes": ["ansi", "rgb_array"], "render_fps": 4}  # noqa: RUF012

    def __init__(
        self,
        grid_map: GridMap,
        events: EventSpec,
        config: GridWorldConfig | None = None,
        render_mode: str | None = None,
    ) -> None:
        config = config if config is not None else GridWorldConfig()
        if events.kind is not EventKind.PERSON and config.person_channel:
            raise ValueError("the person channel needs person events")
        self.render_mode = render_mode
        self._init_grid(grid_map, events, config, 4 if config.person_channel else 3)
        self._reset_state(start_cell=int(self._free[0]), time_limit_s=np.inf)

    # -- world interface ----------------------------------------------------------------------

    @property
    def robot_cell(self) -> int:
        """The robot's cell."""
        return self._robot

    # -- Gymnasium API ------------------------------------------------------------------------

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """Starts a run: no pending events, nothing seen but the start cell.

        Options:
            start_cell: the robot's start cell (default: a free cell drawn from the seed).
            time_limit_s: see ``set_time_limit`` (default: none).
        """
        super().reset(seed=seed)
        options = options or {}
        start = options.get("start_cell")
        if start is None:
            start = int(self.np_random.choice(self._free))
        elif not (0 <= int(start) < self._mask.size and self._mask[int(start)]):
            raise ValueError(f"start cell {start} is not a free cell")
        self._reset_state(int(start), float(options.get("time_limit_s", np.inf)))
        return self._observation(), self._info(np.array([self._robot]), np.zeros(1), [], 0, False)

    def _reset_state(self, start_cell: int, time_limit_s: float) -> None:
        self._reset_sweep(time_limit_s)
        self._t = 0
        self._robot = start_cell
        self._last_seen.flat[start_cell] = 0.0
        self.events = self._new_event_field()

    def step(self, action: int) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """Drives to the goal cell ``action`` (see the class docstring)."""
        goal = self._goal_of(action)
        invalid = not self._mask[goal]
        path = self._paths.path(self._robot, self._robot if invalid else goal)
        room_s = self.time_limit_s - self._t
        if path.size > room_s:
            path = path[: max(int(room_s), 0)]
        t0 = self._t
        detected = self.events.advance(path, t0) if path.size else []
        times = np.arange(t0 + 1, t0 + 1 + path.size, dtype=np.float64)
        self._last_seen.flat[path] = times
        if path.size:
            self._robot = int(path[-1])
        self._t = t0 + int(path.size)
        reward = self._end_decision(len(detected))
        info = self._info(path, times, detected, path.size, invalid)
        return self._observation(), reward, False, self._truncated(), info

    def _draw_extra_channels(self, obs: np.ndarray) -> None:
        if self.config.person_channel:
            obs[PERSON_CHANNEL].flat[self.events.person_cell] = 1.0

    def render(self) -> str | np.ndarray | None:
        """The grid now, as ``render_mode`` asks.

        ``ansi``: ``#`` wall, ``R`` robot, ``P`` person, digits = pending events. ``rgb_array``:
        (H * RGB_CELL_PX, W * RGB_CELL_PX, 3) uint8, walls dark, free cells white, shaded grey
        by how long ago they were seen (black: never), pending events orange, the person blue
        and the robot red.
        """
        if self.render_mode == "ansi":
            chars = np.where(self.grid_map.blocked, "#", ".").astype("<U1")
            for cell, count in self.events.pending_cells().items():
                chars.flat[cell] = str(min(count, 9))
            if self.events.person_cell >= 0:
                chars.flat[self.events.person_cell] = "P"
            chars.flat[self._robot] = "R"
            return "\n".join("".join(row) for row in chars) + "\n"
        if self.render_mode == "rgb_array":
            seen = uncertainty_channel(self._last_seen, self.time_s, self.alpha_per_s)
            shade = (80 + 175 * seen).astype(np.uint8)
            image = np.repeat(shade[..., None], 3, axis=2)
            image[self.grid_map.blocked] = (40, 40, 40)
            for cell in self.events.pending_cells():
                image.reshape(-1, 3)[cell] = (255, 140, 0)
            if self.events.person_cell >= 0:
                image.reshape(-1, 3)[self.events.person_cell] = (30, 90, 255)
            image.reshape(-1, 3)[self._robot] = (220, 20, 20)
            return np.kron(image, np.ones((RGB_CELL_PX, RGB_CELL_PX, 1), np.uint8))
        return None


def neighbour_table(blocked: np.ndarray) -> np.ndarray:
    """(H*W, 4) int64: each cell's free 4-neighbours packed first, then -1."""
    height, width = blocked.shape
    table = np.full((blocked.size, 4), -1, dtype=np.int64)
    for cell in np.flatnonzero(~blocked):
        row, col = divmod(int(cell), width)
        k = 0
        for d_row, d_col in MOVES_4:
            r2, c2 = row + d_row, col + d_col
            if 0 <= r2 < height and 0 <= c2 < width and not blocked[r2, c2]:
                table[cell, k] = r2 * width + c2
                k += 1
    return table


@dataclass(frozen=True)
class GridWorldSpec:
    """A gridworld's recipe (a ``WorldFactory``): the map, the event instance and its settings.

    Attributes:
        events: "binomial", "periodic" or "person".
        bound: most pending events per cell (None: unbounded).
        instance: the instance seed (event places and rates).
        alpha_per_s: rate of the uncertainty channel ``exp(-alpha * t_d)``.
        person_channel: add the person's cell as an input channel (person events).
        lifetime_s: seconds after which an undetected event vanishes (None: never).
        map_path: map file (None: the default 20x20 house).
        n_locations: event locations of a location process (paper: 5).
        period_range_s: range of a periodic location's period (paper: 10 to 50 s).
        binomial_p_range: range of a binomial location's per-second probability (1/50 to 1/10).
        person_step: "second" or "decision": when the person steps (``EventSpec``).
        person_may_stay: the person may stand still (``EventSpec``).
        adt_missed: how ADT counts a vanished event ("now", the paper's, or "vanished").
        robots: robots sweeping together (1: ``GridWorld``; more: ``TeamGridWorld``, beyond the
            paper).
        team_channel: a team's observation channel of the other robots' cells and goals.
        team_exclusion: a team's valid goals leave out the other robots' cells and goals.
    """

    events: str = "periodic"
    bound: int | None = 1
    instance: int = 0
    alpha_per_s: float = GridWorldConfig.alpha_per_s
    person_channel: bool = False
    lifetime_s: float | None = None
    map_path: str | None = None
    n_locations: int = N_LOCATIONS
    period_range_s: tuple[int, int] = EventSpec.period_range_s
    binomial_p_range: tuple[float, float] = EventSpec.binomial_p_range
    person_step: str = PersonStep.SECOND.value
    person_may_stay: bool = False
    adt_missed: str = "now"
    robots: int = 1
    team_channel: bool = False
    team_exclusion: bool = False

    def make(self) -> GridWorld:
        """A fresh world (a ``TeamGridWorld`` for more than one robot)."""
        grid_map = load_grid_map(self.map_path if self.map_path is not None else DEFAULT_MAP)
        events = EventSpec(
            kind=self.events,
            bound=self.bound,
            instance=self.instance,
            lifetime_s=self.lifetime_s,
            n_locations=self.n_locations,
            period_range_s=tuple(self.period_range_s),
            binomial_p_range=tuple(self.binomial_p_range),
            person_step=PersonStep(self.person_step),
            person_may_stay=self.person_may_stay,
        )
        config = GridWorldConfig(
            alpha_per_s=self.alpha_per_s,
            person_channel=self.person_channel,
            adt_missed=self.adt_missed,
        )
        if self.robots != 1:
            from csweep_mj.core.team_gridworld import TeamGridWorld

            return TeamGridWorld(
                grid_map, events, self.robots, config, self.team_channel, self.team_exclusion
            )
        return GridWorld(grid_map, events, config)

    def make_eval_worlds(self) -> list[GridWorld]:
        """The world of the greedy evaluations: one like the training world."""
        return [self.make()]

    def as_record(self) -> dict[str, Any]:
        """The recipe's fields as JSON values, those added since the first results
        (``LATER_FIELDS``) only where they differ from their defaults, so that what a record
        held before they existed it holds byte for byte."""
        fields = asdict(self)
        for name, default in LATER_FIELDS.items():
            if fields[name] == default:
                del fields[name]
        return fields

    def details(self, world: GridWorld) -> dict[str, Any]:
        """The recipe's fields (``as_record``) and the name of ``world``'s map (for the policy
        metadata)."""
        return {**self.as_record(), "map": world.grid_map.name}


LATER_FIELDS: dict[str, Any] = {
    "adt_missed": "now",
    "robots": 1,
    "team_channel": False,
    "team_exclusion": False,
}
"""``GridWorldSpec`` fields added after results were first written, with their defaults."""


def make_gridworld(
    events: str | EventKind,
    bound: int | None,
    instance: int,
    *,
    alpha_per_s: float = GridWorldConfig.alpha_per_s,
    person_channel: bool = False,
    lifetime_s: float | None = None,
    map_path: str | Path | None = None,
    person_step: str = PersonStep.SECOND.value,
    person_may_stay: bool = False,
) -> GridWorld:
    """Builds a gridworld from plain arguments (the CLI's entry point; ``GridWorldSpec.make``).

    Args:
        events: "binomial", "periodic" or "person".
        bound: most pending events per cell (None: unbounded).
        instance: instance seed.
        alpha_per_s: uncertainty-channel rate.
        person_channel: add the person channel (person events only).
        lifetime_s: optional event lifetime.
        map_path: map file (default ``assets/grids/house20.txt``).
        person_step: when the person steps, "second" or "decision" (person events).
        person_may_stay: the person may stand still (person events).
    """
    return GridWorldSpec(
        events=events,
        bound=bound,
        instance=instance,
        alpha_per_s=alpha_per_s,
        person_channel=person_channel,
        lifetime_s=lifetime_s,
        map_path=None if map_path is None else str(map_path),
        person_step=person_step,
        person_may_stay=person_may_stay,
    ).make()
