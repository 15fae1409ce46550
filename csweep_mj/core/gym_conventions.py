"""The worlds as Gymnasium's tools expect them: what ``gymnasium.make("csweep/...")`` returns.

A world's own infos serve this project's agents: ``action_mask`` is bool (they index with it)
and the per-step lists (``seen_cells``, ``sight_cells``, ...) have a length that varies from step
to step. ``GymConventions`` wraps a world for Gymnasium's conventions:

* ``action_mask`` is ``int8`` (1 = a valid goal), as ``Discrete.sample(mask=...)`` takes it;
* the per-step lists, whose lengths vary, are replaced by arrays of one size, so that vector
  envs (``gymnasium.make_vec``) can stack every info: ``last_seen_s`` (H*W,) float64, the time
  each cell was last seen (``-inf``: never; the per-step ``seen_cells`` are the cells whose time
  is the step's), and ``detected_per_cell`` (H*W,) int64, the events detected in each cell during
  the step. ``ragged_info=True`` keeps the world's own lists (then a vector env cannot stack
  them);
* ``time_limit_s`` truncates every run at that many simulated seconds (a reset's
  ``options["time_limit_s"]`` still wins). Gymnasium's ``TimeLimit(N)`` counts *decisions*
  (steps), each of which lasts as long as its drive.

Nothing else changes: observations, rewards, the world's clock and its metrics are the world's.
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np

RAGGED_KEYS = ("seen_cells", "seen_times_s", "sight_cells", "sight_times_s", "detected_cells")
"""The info keys whose arrays vary in length from step to step."""


class GymConventions(gym.Wrapper):
    """A world with Gymnasium's conventions (see the module docstring).

    Args:
        env: a world (a ``SweepEnv``).
        time_limit_s: simulated seconds after which every run is truncated (``inf``: never).
        ragged_info: keep the world's per-step lists instead of the fixed-size arrays.
    """

    def __init__(
        self, env: gym.Env, time_limit_s: float = math.inf, ragged_info: bool = False
    ) -> None:
        super().__init__(env)
        if not time_limit_s > 0:
            raise ValueError(f"time_limit_s must be > 0, got {time_limit_s}")
        self.time_limit_s = float(time_limit_s)
        self.ragged_info = ragged_info

    def reset(
        self, *, seed: int | None = None, options: dict[str, Any] | None = None
    ) -> tuple[np.ndarray, dict[str, Any]]:
        """The world's reset, with the wrapper's time limit unless ``options`` give one."""
        options = {"time_limit_s": self.time_limit_s, **(options or {})}
        obs, info = self.env.reset(seed=seed, options=options)
        return obs, self._info(info)

    def step(self, action: Any) -> tuple[np.ndarray, float, bool, bool, dict[str, Any]]:
        """The world's step, with the infos in Gymnasium's form."""
        obs, reward, terminated, truncated, info = self.env.step(action)
        return obs, reward, terminated, truncated, self._info(info)

    def _info(self, info: dict[str, Any]) -> dict[str, Any]:
        out = dict(info)
        out["action_mask"] = np.asarray(info["action_mask"], dtype=np.int8)
        if self.ragged_info:
            return out
        n_cells = out["action_mask"].size
        for key in RAGGED_KEYS:
            del out[key]
        out["last_seen_s"] = self.env.unwrapped.last_seen_s.reshape(-1)
        out["detected_per_cell"] = np.bincount(info["detected_cells"], minlength=n_cells)
        return out
