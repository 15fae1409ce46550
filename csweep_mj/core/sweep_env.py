"""The world contract of ``csweep_mj.core.world``, written once: a base class for every world.

``SweepEnv`` holds what every world shares: the ``(C, H, W)`` observation assembled from a grid
of last-seen times, the robot's cell and any extra channels; the telescoping-reward bookkeeping
(``n``, ``phi_n``, ``t_n``); the common ``info`` dict; ``set_time_limit`` and the truncation
rule. A world subclasses it and keeps only what is its own: how a step moves the robot and the
clock, and what the robot sees on the way.

A subclass:

* sets ``observation_space`` and ``action_space`` and calls ``_set_obstacles`` (again whenever
  its map changes);
* implements ``grid_shape``, ``time_s``, ``robot_cell`` and ``alpha_per_s``;
* in ``reset``, seeds through ``super().reset(seed=seed)``, calls ``_reset_sweep`` and then
  marks what the robot sees at time 0 in ``_last_seen``;
* in ``step``, checks the goal with ``_goal_of``, moves the robot and its clock, writes each
  sighting's time into ``_last_seen``, then takes the reward from ``_end_decision`` and the
  truncation from ``_truncated``;
* keeps ``_mask``, the valid goals now, and builds its infos with ``_sweep_info`` (adding keys
  of its own after the common ones).
"""

from __future__ import annotations

import abc
from typing import Any

import gymnasium as gym
import numpy as np

from csweep_mj.core.metrics import MetricsLedger
from csweep_mj.core.world import (
    OBSTACLE_CHANNEL,
    ROBOT_CHANNEL,
    UNCERTAINTY_CHANNEL,
    telescoping_reward,
)

TIME_EPS_S = 1e-9
"""Clocks counted in control ticks reach a time limit within this (a run stops there)."""


def uncertainty_channel(
    last_seen_s: np.ndarray, now_s: float, alpha_per_s: float, out: np.ndarray | None = None
) -> np.ndarray:
    """The observation's uncertainty channel: ``exp(-alpha * (now_s - last_seen_s))``.

    A cell never seen (``-inf``) gives 0. Every world computes its channel here, so a grid of
    last-seen times rebuilt from the infos gives the observation's channel bit for bit.

    Args:
        last_seen_s: (H, W) float64, seconds since reset when each cell was last seen.
        now_s: seconds since reset now.
        alpha_per_s: the channel's rate.
        out: (H, W) float32 to write into (a new array when None).

    Returns:
        (H, W) float32, ``out`` when given.
    """
    if out is None:
        out = np.empty(last_seen_s.shape, dtype=np.float32)
    np.subtract(last_seen_s, now_s, out=out, casting="same_kind")
    out *= alpha_per_s
    np.exp(out, out=out)
    return out


class SweepEnv(gym.Env, abc.ABC):
    """A continual-area-sweeping world: the shared half of the contract in ``core.world``.

    Attributes:
        time_limit_s: the run is truncated at this time (seconds since reset; ``inf``: never).
        metrics: the run's ADT and DPS ledger (new at each reset).
    """

    time_limit_s: float = np.inf
    adt_missed: str = "now"
    """How ADT counts an event that vanished undetected (``metrics.MISSED_RULES``)."""
    metrics: MetricsLedger
    _mask: np.ndarray
    """(H*W,) bool: the valid goals now (kept by the subclass)."""
    _last_seen: np.ndarray
    """(H, W) float64: seconds since reset when each cell was last seen (``-inf``: never)."""

    # -- what a world defines -----------------------------------------------------------------

    @property
    @abc.abstractmethod
    def grid_shape(self) -> tuple[int, int]:
        """(H, W) of the grid the actions index."""

    @property
    @abc.abstractmethod
    def time_s(self) -> float:
        """Seconds since reset."""

    @property
    @abc.abstractmethod
    def robot_cell(self) -> int:
        """The robot's cell now (flat index)."""

    @property
    @abc.abstractmethod
    def alpha_per_s(self) -> float:
        """Rate of the uncertainty channel ``exp(-alpha * t_d)``."""

    @property
    def last_seen_s(self) -> np.ndarray:
        """(H, W) float64: seconds since reset when each cell was last seen (``-inf``: never),
        a copy."""
        return self._last_seen.copy()

    def _draw_extra_channels(self, obs: np.ndarray) -> None:
        """Fills the observation's channels after the uncertainty channel (none by default)."""

    # -- the shared contract ------------------------------------------------------------------

    def set_time_limit(self, time_limit_s: float) -> None:
        """Truncates the run at ``time_limit_s`` seconds since reset (``inf`` for none)."""
        self.time_limit_s = float(time_limit_s)

    def _set_obstacles(self, blocked: np.ndarray) -> None:
        """Sets the obstacle channel (1 = blocked) of every observation from now on."""
        self._obs_template = np.zeros(self.observation_space.shape, dtype=np.float32)
        self._obs_template[OBSTACLE_CHANNEL] = blocked

    def _reset_sweep(self, time_limit_s: float) -> None:
        """Starts the contract's state of a run: the time limit, a new metrics ledger, no
        decision taken and no cell seen."""
        self.time_limit_s = float(time_limit_s)
        self.metrics = MetricsLedger(self.adt_missed)
        self._n = 0
        self._phi = 0
        self._prev_phi = 0
        self._prev_t_s = 1.0
        self._last_seen = np.full(self.grid_shape, -np.inf)

    def _goal_of(self, action: int) -> int:
        """The action as a goal cell.

        Raises:
            ValueError: the action is not a cell of the grid.
        """
        goal = int(action)
        n_cells = self.grid_shape[0] * self.grid_shape[1]
        if not 0 <= goal < n_cells:
            raise ValueError(f"action {action} is outside the grid of {n_cells} cells")
        return goal

    def _end_decision(self, n_detected: int) -> float:
        """Counts the decision just ended (``n_detected`` events found) and returns its reward.

        The reward is the paper's telescoping reward with ``phi_n`` the detections and ``t_n``
        the seconds since reset (``telescoping_reward``).
        """
        self._n += 1
        self._phi += n_detected
        t_n = self.time_s
        reward = telescoping_reward(self._n, self._phi, t_n, self._prev_phi, self._prev_t_s)
        self._prev_phi, self._prev_t_s = self._phi, t_n
        return reward

    def _truncated(self) -> bool:
        """Whether the run has reached its time limit."""
        return self.time_s >= self.time_limit_s - TIME_EPS_S

    def _observation(self) -> np.ndarray:
        """The observation now (a new array)."""
        obs = self._obs_template.copy()
        uncertainty_channel(
            self._last_seen, self.time_s, self.alpha_per_s, out=obs[UNCERTAINTY_CHANNEL]
        )
        obs[ROBOT_CHANNEL].flat[self.robot_cell] = 1.0
        self._draw_extra_channels(obs)
        return obs

    def _sweep_info(
        self,
        *,
        duration_s: float,
        seen_cells: np.ndarray,
        seen_times_s: np.ndarray,
        sight_cells: np.ndarray | list[int],
        sight_times_s: np.ndarray | list[float],
        detected: list[int],
        invalid: bool,
    ) -> dict[str, Any]:
        """The info keys every world gives (``core.world``), after a step or a reset.

        Args:
            duration_s: seconds the step took (0 at reset).
            seen_cells: cells seen during the step, each once.
            seen_times_s: when each of them was last seen.
            sight_cells: where the robot's sensing was centred at each sighting, in order.
            sight_times_s: the time of each sighting.
            detected: the cell of each event detected during the step.
            invalid: the action was not a valid goal.
        """
        return {
            "action_mask": self._mask.copy(),
            "robot_cell": self.robot_cell,
            "time_s": self.time_s,
            "duration_s": float(duration_s),
            "detections": len(detected),
            "detections_total": self._phi,
            "seen_cells": np.asarray(seen_cells, dtype=np.int64),
            "seen_times_s": seen_times_s,
            "sight_cells": np.array(sight_cells, dtype=np.int64).reshape(-1),
            "sight_times_s": np.array(sight_times_s, dtype=np.float64).reshape(-1),
            "detected_cells": np.asarray(detected, dtype=np.int64),
            "invalid_action": invalid,
        }
