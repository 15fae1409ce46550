"""Every world of the contract (``core.world``) as a ``dm_env.Environment``, beside Gymnasium.

DeepMind's environment API, as dm_control's suite serves it: ``reset`` and ``step`` return
``TimeStep``s (FIRST, then MID, then LAST when the run reaches its time limit), with specs:

- ``observation_spec()``: a dict of ``grid``, the ``(C, H, W)`` float32 state in [0, 1] (the
  Gymnasium observation), ``action_mask``, the ``(H*W,)`` bool free cells that are valid goals
  now (dm_env specs have no masks of their own, so the mask travels with the observation, as
  Gymnasium's ``info["action_mask"]`` does), and ``time_s``, the world's clock;
- ``action_spec()``: a ``DiscreteArray`` over the ``H*W`` cells. A cell outside the mask is
  accepted and counts as a wait where the robot is, as in the Gymnasium API;
- ``reward_spec()``: the float64 telescoping reward; ``discount_spec()`` 1.0 throughout (the
  problem is average-reward; a LAST step is a truncation, never a termination).

``step`` after a LAST step starts the next run, seeded ``seed + runs so far``, as is ``reset``.
"""

from __future__ import annotations

from typing import Any

import dm_env
import numpy as np
from dm_env import specs


class DmEnvWorld(dm_env.Environment):
    """A world of the contract behind the ``dm_env.Environment`` interface.

    Args:
        world: the world (a ``GridWorld``, a ``HouseWorld``; anything of ``core.world``).
        seed: the first run's seed; each later run takes the next.
        time_limit_s: each run ends (a LAST step) after this many simulated seconds; None:
            never.
    """

    def __init__(self, world: Any, seed: int = 0, time_limit_s: float | None = None) -> None:
        self._world = world
        self._seed = int(seed)
        self._time_limit_s = time_limit_s
        self._runs = 0
        self._needs_reset = True

    @property
    def world(self) -> Any:
        """The world inside."""
        return self._world

    def reset(self) -> dm_env.TimeStep:
        """Starts a run: a FIRST step with the world's first observation."""
        options = {} if self._time_limit_s is None else {"time_limit_s": self._time_limit_s}
        obs, info = self._world.reset(seed=self._seed + self._runs, options=options)
        self._runs += 1
        self._needs_reset = False
        return dm_env.restart(self._observation(obs, info))

    def step(self, action: Any) -> dm_env.TimeStep:
        """One decision: the robot goes to the cell ``action`` (a fresh run starts instead after
        a LAST step, or before the first)."""
        if self._needs_reset:
            return self.reset()
        obs, reward, terminated, truncated, info = self._world.step(int(action))
        observation = self._observation(obs, info)
        if terminated or truncated:
            self._needs_reset = True
            return dm_env.truncation(float(reward), observation)
        return dm_env.transition(float(reward), observation)

    def observation_spec(self) -> dict[str, specs.Array]:
        """``grid`` (C, H, W) float32 in [0, 1], ``action_mask`` (H*W,) bool, ``time_s``."""
        shape = self._world.observation_space.shape
        height, width = self._world.grid_shape
        return {
            "grid": specs.BoundedArray(shape, np.float32, 0.0, 1.0, name="grid"),
            "action_mask": specs.Array((height * width,), bool, name="action_mask"),
            "time_s": specs.Array((), np.float64, name="time_s"),
        }

    def action_spec(self) -> specs.DiscreteArray:
        """A goal cell: its flat index in the ``H x W`` grid."""
        height, width = self._world.grid_shape
        return specs.DiscreteArray(height * width, dtype=np.int64, name="goal_cell")

    def _observation(self, obs: np.ndarray, info: dict[str, Any]) -> dict[str, np.ndarray]:
        return {
            "grid": np.asarray(obs, dtype=np.float32),
            "action_mask": np.asarray(info["action_mask"], dtype=bool),
            "time_s": np.float64(info["time_s"]),
        }
