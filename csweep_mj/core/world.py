"""The world interface every agent relies on, shared by the gridworld and the MuJoCo house.

A *world* is a Gymnasium environment whose action is a goal cell (a flat index into an ``(H, W)``
grid) and whose step runs until the robot reaches that cell (or stops trying). Agents never look
inside a world beyond what is listed here, so every agent runs in both worlds. The contract is
implemented once, in ``csweep_mj.core.sweep_env.SweepEnv``, which every world subclasses.

Observation:
    ``(C, H, W)`` float32: channel 0 obstacles (1 = blocked), channel 1 the robot's cell (one-hot),
    channel 2 ``exp(-alpha * t_d)`` with ``t_d`` the seconds since the cell was last seen (0 for a
    cell never seen), then any extra channels (e.g. the person's cell).

Info keys (``reset`` and ``step``):
    action_mask (H*W,) bool: the cells that are valid goals now.
    robot_cell int: the robot's cell after the step.
    time_s float: seconds since reset (``t_n``).
    duration_s float: seconds this step took (0 at reset).
    detections int: events detected during this step.
    detections_total int: events detected since reset (``phi_n``).
    seen_cells (k,) int64: cells observed during the step, each at most once (its last
        sighting).
    seen_times_s (k,) float64: when each of ``seen_cells`` was observed (seconds since reset).
    sight_cells (s,) int64: where the robot's sensing was centred at each sighting during the
        step, in order (gridworld: each cell entered; house: the robot's cell at each
        once-a-second sighting, the centre of the disc it sees).
    sight_times_s (s,) float64: the time of each sighting. From the reset's and every step's
        sightings, marked with the world's footprint, anyone rebuilds the last-seen grid (and so
        the uncertainty channel) at any sighting time.
    detected_cells (d,) int64: the cell of each event detected during the step.
    invalid_action bool: the action was not a valid goal (the robot waited one second instead).

Reward: ``telescoping_reward`` with ``n`` the decisions, ``phi_n`` the detections and ``t_n`` the
seconds since reset, so the rewards of steps 1..n sum to ``n * phi_n / t_n - phi_1 / t_1``.

Reset options: ``time_limit_s`` truncates the run at that time (the last step is cut short, and
the step that reaches it returns ``truncated``); ``set_time_limit`` changes it during a run. The
attribute ``metrics`` (a ``MetricsLedger``) measures ADT and DPS, and ``dps_upper_bound`` is the
instance's long-run bound on DPS.

Agents (``Agent``) are built for one world (they may read its grid shape, free cells and planned
paths), then driven by the evaluation loop (``csweep_mj.core.evaluation``)::

    obs, info = world.reset(seed=s)
    agent.reset(obs, info)
    while ...:
        action = agent.act(obs, info)
        obs, reward, terminated, truncated, info = world.step(action)
        agent.observe(action, reward, obs, info)

A trainer builds its worlds from a ``WorldFactory`` (the gridworld's is
``csweep_mj.core.gridworld.GridWorldSpec``).

Optional parts, for trainers:

* ``draws_own_start`` (a bool attribute, False where absent): the world's free cells change at
  each reset (the house model draws a new furniture layout), so a trainer resets it without a
  ``start_cell`` and the world draws a seeded start itself.
* ``snapshot()`` and ``restore(snapshot)``: the whole state of a run, saved and put back, so
  that a trainer can try other actions from one state (branching) and then go on as if it had
  not. A world without them cannot branch.
"""

from __future__ import annotations

from typing import Any, ClassVar, Protocol, runtime_checkable

import numpy as np

OBSTACLE_CHANNEL = 0
ROBOT_CHANNEL = 1
UNCERTAINTY_CHANNEL = 2


def telescoping_reward(n: int, phi_n: float, t_n: float, phi_prev: float, t_prev: float) -> float:
    """The paper's Proposition reward for decision step ``n`` (1-based).

    ``r_1 = 0`` and ``r_n = n * phi_n / t_n - (n - 1) * phi_{n-1} / t_{n-1}``, so the rewards of
    steps 1..n sum to ``n * phi_n / t_n - phi_1 / t_1`` and their average tends to DPS.
    """
    if n <= 1:
        return 0.0
    return n * phi_n / t_n - (n - 1) * phi_prev / t_prev


@runtime_checkable
class SweepWorld(Protocol):
    """What an agent may ask of a world besides the Gymnasium API."""

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(H, W) of the grid the actions index."""
        ...

    @property
    def free_cells(self) -> np.ndarray:
        """(n_free,) int64: flat indices of the cells that are goals, in row-major order."""
        ...

    @property
    def time_s(self) -> float:
        """Seconds since reset."""
        ...

    def path_table(self, src_cell: int) -> PathTable:
        """Planned paths from ``src_cell`` to every free cell, as the world will drive them."""
        ...


class PathTable(Protocol):
    """Planned paths from one cell to every free cell (targets in ``free_cells`` order).

    Attributes:
        cells: (n_free, max_len) integer, the cells the robot passes through on each path,
            padded with -1; the last cell of each path is its target. A path to the source cell
            itself is ``[src]`` (the robot waits there).
        arrival_s: (n_free, max_len) float64, seconds after departure when each cell is reached
            (0 where padded).
        duration_s: (n_free,) float64, seconds each path takes.
    """

    cells: np.ndarray
    arrival_s: np.ndarray
    duration_s: np.ndarray


@runtime_checkable
class Agent(Protocol):
    """Chooses goal cells, in the gridworld and in the house (see the module docstring)."""

    name: str

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Forgets the previous run (not what was learned) and notes the start state."""
        ...

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The flat index of the next goal cell (a cell where ``info["action_mask"]`` is True)."""
        ...

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Learns from the outcome of ``action``."""
        ...


class WorldFactory(Protocol):
    """How to build a world: a frozen dataclass whose fields are the recipe.

    A trainer builds every world it trains and evaluates in with ``make`` and records
    ``details`` in its policy files; it stores the factory as ``dataclasses.asdict`` in JSON (so
    its fields must be JSON-ready values).
    """

    __dataclass_fields__: ClassVar[dict[str, Any]]

    def make(self) -> Any:
        """A fresh world serving the world interface of this module (Gymnasium API included)."""
        ...

    def make_eval_worlds(self) -> list[Any]:
        """The worlds of the greedy evaluations (their mean DPS is an evaluation's)."""
        ...

    def details(self, world: Any) -> dict[str, Any]:
        """How ``world`` (made by ``make``) was built, JSON-ready, for the policy metadata."""
        ...
