"""Deep R-learning for DPS-max (paper section IV-C, Algorithm 1; training protocol of V-A).

Algorithm 1, and where each line lives here:

1. empty replay buffer ``D`` -- ``ReplayBuffer``;
2. network ``Q`` with random ``theta = theta^-`` -- ``QNet`` and a copy of its parameters;
3. ``rho = 0``;
4. for t = 1..M (``GroupTrainer``):
5. choose ``a_t`` epsilon-greedily;
6. execute it, store ``(s_t, a_t, r_t, s_t+1)`` in ``D``;
7. sample a batch from ``D``;
8. ``q_max = Q(s_j+1, argmax_a Q(s_j+1, a; theta); theta^-)`` -- ``double_q_targets``;
9. ``y_j = r_j - rho + q_max`` -- ``double_q_targets``;
10. a gradient step on ``(y_j - Q(s_j, a_j; theta))^2`` -- ``r_learning_gradient`` (the
    gradient) and ``r_learning_step`` (the step), together ``r_learning_update``;
11. ``Delta_j = y_j - Q(s_j, a_j; theta)`` -- the TD errors of the step's loss;
12. ``Delta`` = mean of ``Delta_j`` over the entries with ``|Q(s_j, a_j) - max_a Q(s_j, a)| <
    delta`` -- ``rho_update``;
13-14. if that set is not empty, ``rho += alpha * Delta`` -- ``rho_update``;
15. every ``tau`` steps ``theta^- = theta`` -- ``r_learning_step``.

Two implementation choices, both exact in what they compute: the network call that chooses
``a_t`` (line 5) also evaluates the batch's next states (line 8), so the batch of step ``t`` is
drawn just before ``(s_t, a_t, ...)`` is stored (it is drawn from ``D`` of step ``t - 1``; the
new transition can be drawn from step ``t + 1`` on), which saves one network call per step; and
line 11's TD errors are those of line 10's loss (``theta`` before the gradient step), as the
paper's "the TD errors of the batch are averaged" reads.

Reward modes (``RLearningConfig.reward``):

* ``telescoping`` (the paper): ``r_j`` is the world's Proposition reward ``n phi_n / t_n -
  (n-1) phi_{n-1} / t_{n-1}``, so rho estimates DPS through the average reward per decision.
* ``smdp-rate`` (beyond the paper, the classical SMDP average-reward target):
  ``y_j = d_j - rho * tau_j + q_max`` with ``d_j`` the step's detections and ``tau_j`` its
  duration in seconds; rho then estimates detections per second directly, and lines 12-14
  become the classical SMDP rule ``rho += alpha * (sum d_j / sum tau_j - rho)`` over the same
  near-greedy entries (see ``rho_update``).

Training protocol (V-A): each run starts at a random free cell, runs ``decisions_per_reset``
(50) epsilon-greedy decisions and is reset to a random cell; every ``eval_interval_steps``
(20,000) the greedy policy is evaluated from a random start for ``eval_duration_s`` simulated
seconds, the best weights so far are written to the policy file, and training stops once DPS
has not improved for ``patience`` (10) evaluations. The whole training state (weights, target
weights, optimiser, rho, replay buffer, random streams, evaluation history) is written
atomically at every evaluation to ``<policy>.resume``; a killed run started again with the same
arguments continues from there and ends bit for bit where an unbroken run ends.

``GroupTrainer`` trains K instances in lockstep in one K-member network (one batched network
call per step for all of them, independent parameters, optimiser moments, rho and data).

Overlap (compiled backend). A network pass starts on its threads but the calling one, which
does other work first and then joins them (``meanwhile`` of ``QNet.forward`` and
``QNet.td_gradient``). Each step runs two passes: the TD pass (the targets of lines 8-9,
``DoubleQTargets``; line 10's forward and backward; the Adam step itself,
``compiled_adam_step``) while the greedy actions are picked, the worlds step (lines 5-6) and
the next step's batch is drawn (line 7); then one pass of the online and the target network
on the next step's inputs (its line 5 and line 8 values, with the parameters just stepped)
while rho and tau are updated. The order of every random draw and the arithmetic are those of
one thing at a time, so the results are the same bit for bit.
"""

from __future__ import annotations

import json
import math
import sys
import time
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field, fields, replace
from pathlib import Path
from typing import Any, Literal, Protocol, TextIO

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from csweep_mj import __version__
from csweep_mj.agents import _replay_kernels
from csweep_mj.agents.checkpoint import (
    Policy,
    PolicyMetadata,
    atomic_torch_save,
    check_fits,
    network_to_dict,
    save_policy,
    world_identity,
)
from csweep_mj.agents.qnet import (
    BACKENDS,
    AdamStep,
    DoubleQTargets,
    QNet,
    masked_argmax,
    masked_max,
)
from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.gridworld import GridWorldSpec
from csweep_mj.core.world import OBSTACLE_CHANNEL, ROBOT_CHANNEL, WorldFactory

RewardMode = Literal["telescoping", "smdp-rate"]
REWARD_MODES: tuple[str, ...] = ("telescoping", "smdp-rate")
REPLAY_DTYPES: dict[str, type] = {"float32": np.float32, "float16": np.float16}
RESUME_FORMAT = "csweep_mj.r-learning-resume"
RESUME_FORMAT_VERSION = 1
# Independent random streams of one instance, keyed by its seed and one of these tags.
_TRAIN_STREAM, _SEGMENT_STREAM, _EVAL_STREAM = 0x7A1, 0x5E6, 0xE7A


class RLearningError(ValueError):
    """Settings or state that Deep R-learning cannot use."""


# -- configuration --------------------------------------------------------------------------------


@dataclass(frozen=True)
class RLearningConfig:
    """Every setting of Deep R-learning and its training protocol.

    Attributes:
        world: the world to train in (a ``WorldFactory``; the gridworld's by default).
        network: Q-network preset ("auto": chosen by grid shape, see ``qnet.preset_for_grid``).
        backend: Q-network backend, "im2col", "conv" or "auto" (by grid size and device, see
            ``qnet.QNet``); speed only, the function computed is the same.
        channels_last: channels-last memory in the conv backend (speed only).
        reward: "telescoping" (the paper's reward) or "smdp-rate" (``d - rho * tau`` target).
        learning_rate: Adam step size for theta; the paper gives none, 1e-4 is the common Adam
            step for DQN-style targets (the tiny-map tests use 1e-3 to learn in seconds).
        batch_size: transitions per update (32, DQN's batch).
        buffer_size: transitions kept (50,000: about 1,000 resets' worth, 80 MB at 20x20).
        learning_starts: transitions collected before the first update (1,000, 20 resets: a
            batch drawn from a handful of transitions would repeat them).
        delta: line 12's closeness to greedy ``|Q(s,a) - max Q(s,.)| < delta``, in Q units;
            0.01 is a tenth of a typical per-decision reward (DPS 0.05-0.2), so rho averages
            nearly greedy transitions only.
        rho_step: line 14's step size alpha (the paper's 0.0001).
        target_sync_steps: tau, steps between ``theta^- = theta`` (line 15); 1,000 updates is
            DQN's order and short against the 20,000-step evaluation period.
        epsilon_start: exploration probability at step 0 (1: the first runs are random).
        epsilon_end: exploration probability after the decay (it stays there); 0.1 as in DQN.
        epsilon_decay_steps: steps of the linear decay from start to end (0: always end);
            50,000, an eighth of the paper's typical 400,000-step run.
        decisions_per_reset: epsilon-greedy decisions between resets to a random cell (paper: 50).
        eval_interval_steps: training steps between greedy evaluations (paper: 20,000).
        eval_duration_s: simulated seconds of one evaluation run (a random start each time);
            2,000 s spans the 10-50 s event periods dozens of times.
        patience: evaluations without a DPS improvement before stopping (paper: 10).
        max_steps: cap on training steps: training ends at the first evaluation at or after it
            (the paper's runs stopped near 400,000).
        seed: seed of everything random in training (initial weights, exploration, resets).
        device: torch device ("cpu", "cuda", "cuda:1", ...).
        threads: CPU threads (the network's compiled passes, or torch's, see
            ``GroupTrainer.cpu_threads``); 2 for the two cores of the reference machine, 1 when
            other work shares the cores (a busy core stalls every two-thread pass). With the
            compiled passes the run does not depend on it, bit for bit.
        replay_dtype: storage type of the replay buffer's uncertainty values ("float16" halves
            the memory at a rounding of 2^-11).
        report_every_steps: steps between progress reports (500: a few a second at most).
    """

    world: WorldFactory = field(default_factory=GridWorldSpec)
    network: str = "auto"
    backend: str = "auto"
    channels_last: bool = True
    reward: str = "telescoping"
    learning_rate: float = 1e-4
    batch_size: int = 32
    buffer_size: int = 50_000
    learning_starts: int = 1_000
    delta: float = 0.01
    rho_step: float = 1e-4
    target_sync_steps: int = 1_000
    epsilon_start: float = 1.0
    epsilon_end: float = 0.1
    epsilon_decay_steps: int = 50_000
    decisions_per_reset: int = 50
    eval_interval_steps: int = 20_000
    eval_duration_s: float = 2_000.0
    patience: int = 10
    max_steps: int = 2_000_000
    seed: int = 0
    device: str = "cpu"
    threads: int = 2
    replay_dtype: str = "float32"
    report_every_steps: int = 500

    def __post_init__(self) -> None:
        if self.reward not in REWARD_MODES:
            raise RLearningError(
                f"unknown reward mode {self.reward!r} (choose {', '.join(REWARD_MODES)})"
            )
        if self.backend not in ("auto", *BACKENDS):
            raise RLearningError(
                f"unknown network backend {self.backend!r} (choose auto, {', '.join(BACKENDS)})"
            )
        try:
            device = torch.device(self.device)
        except RuntimeError:
            raise RLearningError(f"unknown torch device {self.device!r}") from None
        if device.type == "cuda" and not torch.cuda.is_available():
            raise RLearningError(f"device {self.device!r}: no CUDA device is available")
        if self.replay_dtype not in REPLAY_DTYPES:
            raise RLearningError(
                f"unknown replay dtype {self.replay_dtype!r} (choose {', '.join(REPLAY_DTYPES)})"
            )
        positive = (
            "batch_size",
            "buffer_size",
            "target_sync_steps",
            "decisions_per_reset",
            "eval_interval_steps",
            "patience",
            "max_steps",
            "threads",
            "report_every_steps",
        )
        for name in positive:
            if getattr(self, name) < 1:
                raise RLearningError(f"{name} must be at least 1, got {getattr(self, name)}")
        for name in ("learning_rate", "rho_step", "delta", "eval_duration_s"):
            if not getattr(self, name) > 0:
                raise RLearningError(f"{name} must be positive, got {getattr(self, name)}")
        for name in ("epsilon_start", "epsilon_end"):
            if not 0.0 <= getattr(self, name) <= 1.0:
                raise RLearningError(f"{name} must lie in [0, 1], got {getattr(self, name)}")
        if self.learning_starts < self.batch_size:
            raise RLearningError(
                f"learning_starts ({self.learning_starts}) must be at least the batch size "
                f"({self.batch_size})"
            )
        if self.epsilon_decay_steps < 0:
            raise RLearningError(
                f"epsilon_decay_steps must be >= 0, got {self.epsilon_decay_steps}"
            )
        if self.eval_interval_steps % self.decisions_per_reset:
            raise RLearningError(
                f"eval_interval_steps ({self.eval_interval_steps}) must be a multiple of "
                f"decisions_per_reset ({self.decisions_per_reset}) so that the training state "
                "is saved between runs"
            )

    def epsilon(self, step: int) -> float:
        """Exploration probability at training step ``step`` (linear decay, then constant)."""
        if step >= self.epsilon_decay_steps:
            return self.epsilon_end
        fraction = step / self.epsilon_decay_steps
        return self.epsilon_start + fraction * (self.epsilon_end - self.epsilon_start)

    def shared_part(self) -> RLearningConfig:
        """The config without its per-instance fields (world None, seed 0): equal in a group."""
        return replace(self, world=None, seed=0)


def _derive_seed(seed: int, stream: int, index: int) -> int:
    """A 32-bit seed for item ``index`` of random stream ``stream`` of ``seed``."""
    return int(np.random.SeedSequence([seed, stream, index]).generate_state(1)[0])


# -- replay buffer --------------------------------------------------------------------------------


@dataclass(frozen=True)
class ReplayBatch:
    """Transitions drawn from a replay buffer (numpy, ready for ``torch.from_numpy``).

    Attributes:
        obs: (B, C, H, W) float32 states ``s_j``.
        actions: (B,) int64 actions ``a_j``.
        rewards: (B,) float32 world rewards ``r_j`` (telescoping).
        detections: (B,) float32 detections during the step ``d_j``.
        durations_s: (B,) float32 seconds the step took ``tau_j``.
        next_obs: (B, C, H, W) float32 next states ``s_j+1``.
        free: (B, H*W) bool cells that were valid actions in ``s_j``.
        next_free: (B, H*W) bool cells that are valid actions in ``s_j+1``.
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    detections: np.ndarray
    durations_s: np.ndarray
    next_obs: np.ndarray
    free: np.ndarray
    next_free: np.ndarray

    @classmethod
    def empty(
        cls,
        lead: tuple[int, ...],
        channels: int,
        grid_shape: tuple[int, int],
        next_obs: np.ndarray | None = None,
    ) -> ReplayBatch:
        """Arrays to draw into: one batch (``lead = (B,)``) or K members' (``(K, B)``).

        Args:
            lead: the leading shape of every field.
            channels, grid_shape: of the observations.
            next_obs: the ``next_obs`` array where it must live elsewhere (a view of the
                network's input array), or None for a new one.
        """
        obs_shape = (*lead, channels, *grid_shape)
        cells = grid_shape[0] * grid_shape[1]
        return cls(
            obs=np.empty(obs_shape, dtype=np.float32),
            actions=np.empty(lead, dtype=np.int64),
            rewards=np.empty(lead, dtype=np.float32),
            detections=np.empty(lead, dtype=np.float32),
            durations_s=np.empty(lead, dtype=np.float32),
            next_obs=np.empty(obs_shape, dtype=np.float32) if next_obs is None else next_obs,
            free=np.empty((*lead, cells), dtype=bool),
            next_free=np.empty((*lead, cells), dtype=bool),
        )

    def member(self, k: int) -> ReplayBatch:
        """Member ``k``'s batch of a K-member one: views of row ``k`` of every field."""
        return ReplayBatch(*(getattr(self, f.name)[k] for f in fields(ReplayBatch)))


class ReplayBuffer:
    """Preallocated ring of transitions with compactly stored observations.

    An observation is stored once (a transition's next state is the following transition's
    state) as the index of its static part (obstacle channel and action mask, kept once per
    distinct map), the robot's cell (the one-hot channel) and the remaining channels
    (uncertainty and any extra knowledge) in ``dtype``. Observations live in their own ring of
    ``obs_capacity`` slots; a transition whose state has been overwritten there is dropped.

    Use: ``begin(obs, free)`` at each reset, then ``add(...)`` after each step.

    Args:
        capacity: transitions kept.
        grid_shape: (H, W).
        channels: observation channels C (at least the obstacle and robot channels).
        obs_capacity: observation slots (default ``capacity + capacity // 10 + 2``: room for a
            reset every 10 transitions or more).
        dtype: storage type of the non-static channels.
    """

    def __init__(
        self,
        capacity: int,
        grid_shape: tuple[int, int],
        channels: int,
        obs_capacity: int | None = None,
        dtype: type = np.float32,
    ) -> None:
        if capacity < 1:
            raise RLearningError(f"replay capacity must be at least 1, got {capacity}")
        if channels < 2:
            raise RLearningError(f"observations need at least 2 channels, got {channels}")
        self.capacity = capacity
        self.obs_capacity = (
            obs_capacity if obs_capacity is not None else capacity + capacity // 10 + 2
        )
        if self.obs_capacity < 2:
            raise RLearningError(f"obs_capacity must be at least 2, got {self.obs_capacity}")
        self.grid_shape = (int(grid_shape[0]), int(grid_shape[1]))
        self.channels = channels
        n_cells = self.grid_shape[0] * self.grid_shape[1]
        self._dynamic = np.zeros((self.obs_capacity, channels - 2, n_cells), dtype=dtype)
        self._static_id = np.zeros(self.obs_capacity, dtype=np.int32)
        self._robot = np.zeros(self.obs_capacity, dtype=np.int32)
        self._obs_id = np.zeros(capacity, dtype=np.int64)
        self._next_id = np.zeros(capacity, dtype=np.int64)
        self._action = np.zeros(capacity, dtype=np.int64)
        self._reward = np.zeros(capacity, dtype=np.float32)
        self._detections = np.zeros(capacity, dtype=np.float32)
        self._duration = np.zeros(capacity, dtype=np.float32)
        self._static_obstacles = np.zeros((0, n_cells), dtype=np.float32)
        self._static_free = np.zeros((0, n_cells), dtype=bool)
        self._static_keys: dict[bytes, int] = {}
        self._n_obs = 0
        self._n_transitions = 0
        self._tail = 0
        self._current = -1

    def __len__(self) -> int:
        """Transitions that can be drawn."""
        return self._n_transitions - self._tail

    def begin(self, obs: np.ndarray, free: np.ndarray) -> None:
        """Notes the state a run starts from (after a reset)."""
        self._current = self._store_obs(obs, free)

    def add(
        self,
        action: int,
        reward: float,
        detections: float,
        duration_s: float,
        next_obs: np.ndarray,
        next_free: np.ndarray,
    ) -> None:
        """Stores the transition from the current state by ``action`` to ``next_obs``.

        Raises:
            RLearningError: no ``begin`` yet.
        """
        if self._current < 0:
            raise RLearningError("ReplayBuffer.add before begin: no current state")
        next_id = self._store_obs(next_obs, next_free)
        slot = self._n_transitions % self.capacity
        self._obs_id[slot] = self._current
        self._next_id[slot] = next_id
        self._action[slot] = action
        self._reward[slot] = reward
        self._detections[slot] = detections
        self._duration[slot] = duration_s
        self._n_transitions += 1
        self._tail = max(self._tail, self._n_transitions - self.capacity)
        self._current = next_id

    def _store_obs(self, obs: np.ndarray, free: np.ndarray) -> int:
        height, width = self.grid_shape
        if obs.shape != (self.channels, height, width):
            raise RLearningError(
                f"observation of shape {obs.shape}, the buffer holds "
                f"{(self.channels, height, width)}"
            )
        robot = obs[ROBOT_CHANNEL].ravel()
        robot_cell = int(np.argmax(robot))
        if robot[robot_cell] != 1.0 or np.count_nonzero(robot) != 1:
            raise RLearningError("the robot channel of an observation is not one-hot")
        obstacles = np.ascontiguousarray(obs[OBSTACLE_CHANNEL], dtype=np.float32).ravel()
        free = np.asarray(free, dtype=bool).ravel()
        key = obstacles.tobytes() + free.tobytes()
        static_id = self._static_keys.get(key)
        if static_id is None:
            static_id = len(self._static_keys)
            self._static_keys[key] = static_id
            self._static_obstacles = np.vstack([self._static_obstacles, obstacles[None]])
            self._static_free = np.vstack([self._static_free, free[None]])
        obs_id = self._n_obs
        slot = obs_id % self.obs_capacity
        self._static_id[slot] = static_id
        self._robot[slot] = robot_cell
        self._dynamic[slot] = obs[2:].reshape(self.channels - 2, -1)
        self._n_obs += 1
        # Drop the transitions whose state was in the slot just overwritten.
        oldest_kept = obs_id - self.obs_capacity
        while (
            self._tail < self._n_transitions
            and self._obs_id[self._tail % self.capacity] <= oldest_kept
        ):
            self._tail += 1
        return obs_id

    def _decode(self, obs_ids: np.ndarray, out: np.ndarray, free_out: np.ndarray) -> None:
        """(B, C, H, W) float32 observations into ``out``, their (B, H*W) free masks into
        ``free_out``.

        Compiled: the obstacle row, the one-hot robot row and the remaining channels of each
        state straight into ``out`` (channels 0 and 1 are the obstacle and robot channels).
        """
        slots = obs_ids % self.obs_capacity
        n = slots.size
        static = self._static_id[slots]
        shape = (n, self.channels, *self.grid_shape)
        if out.shape != shape or out.dtype != np.float32:
            raise RLearningError(f"cannot decode {shape} float32 observations into {out.shape}")
        if not out.flags.c_contiguous:
            raise RLearningError("observations decode into a C-contiguous array only")
        slots = np.ascontiguousarray(slots, dtype=np.int64)
        _replay_kernels.decode(
            out,
            self.channels,
            self.grid_shape[0] * self.grid_shape[1],
            self._static_obstacles,
            self._static_id,
            self._robot,
            self._dynamic,
            int(self._dynamic.dtype == np.float16),
            slots,
        )
        self._take(self._static_free, static, free_out)

    @staticmethod
    def _take(values: np.ndarray, rows: np.ndarray, out: np.ndarray) -> None:
        if out.shape != (rows.size, *values.shape[1:]) or out.dtype != values.dtype:
            raise RLearningError(
                f"cannot draw {rows.size} {values.dtype} rows of {values.shape[1:]} into an "
                f"array of {out.shape} {out.dtype}"
            )
        # (rows are in range: slots modulo the capacity, and static ids the decode checked)
        values.take(rows, axis=0, out=out, mode="clip")

    def sample(
        self, rng: np.random.Generator, batch_size: int, out: ReplayBatch | None = None
    ) -> ReplayBatch:
        """``batch_size`` transitions drawn uniformly with replacement.

        Args:
            rng: the random stream of the draw.
            batch_size: transitions drawn.
            out: the arrays to draw into (``ReplayBatch.empty``; the observations' C-contiguous),
                which the result is; or None for new ones.

        Raises:
            RLearningError: the buffer is empty, or an output array of the wrong shape.
        """
        if len(self) == 0:
            raise RLearningError("cannot sample from an empty replay buffer")
        if out is None:
            out = ReplayBatch.empty((batch_size,), self.channels, self.grid_shape)
        rows = (self._tail + rng.integers(0, len(self), size=batch_size)) % self.capacity
        self._decode(self._obs_id[rows], out.obs, out.free)
        self._decode(self._next_id[rows], out.next_obs, out.next_free)
        self._take(self._action, rows, out.actions)
        self._take(self._reward, rows, out.rewards)
        self._take(self._detections, rows, out.detections)
        self._take(self._duration, rows, out.durations_s)
        return out

    def state_dict(self) -> dict[str, Any]:
        """The buffer's contents as tensors and numbers (for the resume file)."""
        arrays = {
            name: torch.from_numpy(getattr(self, f"_{name}").copy()) for name in _BUFFER_ARRAYS
        }
        return {
            **arrays,
            "counters": torch.tensor([self._n_obs, self._n_transitions, self._tail, self._current]),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        """Restores ``state_dict`` output into a buffer of the same shape.

        Raises:
            RLearningError: the state does not fit this buffer.
        """
        for name in _BUFFER_ARRAYS:
            array = state[name].numpy()
            current = getattr(self, f"_{name}")
            if name.startswith("static_"):
                if array.shape[1:] != current.shape[1:]:
                    raise RLearningError("resume state's replay buffer has another grid")
            elif array.shape != current.shape or array.dtype != current.dtype:
                raise RLearningError(
                    f"resume state's replay buffer does not fit ({name} {array.shape} "
                    f"{array.dtype}, want {current.shape} {current.dtype})"
                )
            setattr(self, f"_{name}", array.copy())
        n_cells = self.grid_shape[0] * self.grid_shape[1]
        if (
            self._static_obstacles.dtype != np.float32
            or self._static_obstacles.shape[0] != self._static_free.shape[0]
            or not np.all((self._static_id >= 0) & (self._static_id < len(self._static_obstacles)))
            or not np.all((self._robot >= 0) & (self._robot < n_cells))
        ):
            raise RLearningError("resume state's replay buffer is inconsistent")
        self._static_keys = {
            obstacles.tobytes() + free.tobytes(): i
            for i, (obstacles, free) in enumerate(
                zip(self._static_obstacles, self._static_free, strict=True)
            )
        }
        self._n_obs, self._n_transitions, self._tail, self._current = (
            int(v) for v in state["counters"].tolist()
        )


_BUFFER_ARRAYS = (
    "dynamic",
    "static_id",
    "robot",
    "obs_id",
    "next_id",
    "action",
    "reward",
    "detections",
    "duration",
    "static_obstacles",
    "static_free",
)


# -- the update rule ------------------------------------------------------------------------------


@dataclass(frozen=True)
class TensorBatch:
    """K members' batches as tensors (member k's batch in row k).

    Attributes:
        obs: (K, B, C, H, W) float32.
        actions: (K, B) int64.
        rewards: (K, B) float32.
        detections: (K, B) float32.
        durations_s: (K, B) float32.
        next_obs: (K, B, C, H, W) float32.
        free: (K, B, H*W) bool.
        next_free: (K, B, H*W) bool.
    """

    obs: Tensor
    actions: Tensor
    rewards: Tensor
    detections: Tensor
    durations_s: Tensor
    next_obs: Tensor
    free: Tensor
    next_free: Tensor

    @classmethod
    def from_arrays(
        cls,
        arrays: ReplayBatch,
        device: torch.device,
        given: Mapping[str, Tensor] | None = None,
    ) -> TensorBatch:
        """The members' batches drawn into (K, B, ...) arrays, as tensors on ``device``.

        Args:
            arrays: the batches (``ReplayBatch.empty((K, B), ...)``, member k's drawn into
                ``arrays.member(k)``).
            device: where the tensors go.
            given: fields already on ``device`` (e.g. the next states, a view of the
                network's input tensor), by name.
        """
        given = {} if given is None else given
        return cls(
            **{
                f.name: given[f.name]
                if f.name in given
                else torch.from_numpy(getattr(arrays, f.name)).to(device)
                for f in fields(ReplayBatch)
            }
        )


def double_q_targets(
    reward_mode: str,
    rewards: Tensor,
    detections: Tensor,
    durations_s: Tensor,
    rho: Tensor,
    q_next_online: Tensor,
    q_next_target: Tensor,
    next_free: Tensor,
) -> DoubleQTargets:
    """Lines 8-9: the double-DQN R-learning targets ``y_j``, for the TD pass to finish.

    ``q_max = Q(s', argmax_a Q(s', a; theta); theta^-)`` with the argmax over the free cells of
    ``s'``; then ``y = r - rho + q_max`` (telescoping) or ``y = d - rho * tau + q_max``
    (smdp-rate); ``evaluate()`` gives their values.

    Args:
        reward_mode: "telescoping" or "smdp-rate".
        rewards, detections, durations_s: (K, B) step outcomes.
        rho: (K,) average-reward estimates.
        q_next_online: (K, B, H*W) ``Q(s', .; theta)``.
        q_next_target: (K, B, H*W) ``Q(s', .; theta^-)``.
        next_free: (K, B, H*W) bool free cells of ``s'``.
    """
    if reward_mode == "telescoping":
        offset = rewards - rho[:, None]
    elif reward_mode == "smdp-rate":
        offset = detections - rho[:, None] * durations_s
    else:
        raise RLearningError(f"unknown reward mode {reward_mode!r}")
    return DoubleQTargets(offset, q_next_online, q_next_target, next_free)


def rho_update(
    reward_mode: str,
    rho: Tensor,
    td_errors: Tensor,
    near_greedy: Tensor,
    detections: Tensor,
    durations_s: Tensor,
    rho_step: float,
) -> tuple[Tensor, Tensor]:
    """Lines 12-14: move rho by the average error of the near-greedy entries ``G``.

    telescoping (Algorithm 1): ``Delta = mean_{j in G} Delta_j``, the mean TD error.
    smdp-rate: ``Delta = sum_G (d_j - rho * tau_j) / sum_G tau_j = sum_G d_j / sum_G tau_j -
    rho``, the classical SMDP rule that moves rho towards the detection rate of the
    near-greedy transitions (the TD error without its ``Q`` terms, whose maximisation bias
    at greedy actions would drag rho down).

    In both, ``rho += rho_step * Delta`` where ``G`` is not empty; rho is unchanged elsewhere.

    Args:
        reward_mode: "telescoping" or "smdp-rate".
        rho: (K,) current estimates.
        td_errors: (K, B) ``Delta_j``.
        near_greedy: (K, B) bool, ``|Q(s_j, a_j) - max_a Q(s_j, a)| < delta``.
        detections: (K, B) detections ``d_j``.
        durations_s: (K, B) step durations ``tau_j``.
        rho_step: the step size alpha.

    Returns:
        ``(new rho (K,), entries used (K,) int64)``.
    """
    weight = near_greedy.to(td_errors.dtype)
    used = near_greedy.sum(dim=1)
    if reward_mode == "telescoping":
        total = (td_errors * weight).sum(dim=1)
        denominator = weight.sum(dim=1)
    elif reward_mode == "smdp-rate":
        denominator = (durations_s * weight).sum(dim=1)
        total = (detections * weight).sum(dim=1) - rho * denominator
    else:
        raise RLearningError(f"unknown reward mode {reward_mode!r}")
    defined = denominator > 0
    mean = total / torch.where(defined, denominator, torch.ones_like(denominator))
    return torch.where(defined, rho + rho_step * mean, rho), used


@dataclass(frozen=True)
class UpdateResult:
    """What one update did, per member.

    Attributes:
        loss: (K,) mean squared TD error of the batch (before the step).
        rho: (K,) rho after the update.
        td_errors: (K, B) ``Delta_j = y_j - Q(s_j, a_j; theta)``.
        near_greedy: (K, B) bool entries that moved rho.
    """

    loss: Tensor
    rho: Tensor
    td_errors: Tensor
    near_greedy: Tensor


def next_state_values(
    net: QNet,
    target_params: Tensor,
    next_obs: Tensor,
    meanwhile: Callable[[], None] | None = None,
) -> tuple[Tensor, Tensor]:
    """Line 8's two network calls in one: ``(Q(s', .; theta), Q(s', .; theta^-))``.

    Args:
        net: the online network (K members).
        target_params: (K, P) target parameters.
        next_obs: (K, B, C, H, W) next states.
        meanwhile: work to run while the pass runs (``QNet.forward``), or None.

    Returns:
        Two (K, B, H*W) tensors, without gradient.
    """
    members = net.members
    with torch.no_grad():
        q = net(next_obs, (net.params, target_params), meanwhile)
    return q[:members], q[members:]


@dataclass(frozen=True)
class TdGradient:
    """Lines 8-10 up to the gradient, per member.

    Attributes:
        q: (K, B, H*W) ``Q(s_j, .; theta)``.
        td_errors: (K, B) ``Delta_j = y_j - Q(s_j, a_j; theta)``.
        grad: (K, P) gradient of the summed members' mean squared TD errors.
        stepped: the optimiser's step was taken in the network's pass already.
    """

    q: Tensor
    td_errors: Tensor
    grad: Tensor
    stepped: bool = False


def compiled_adam_step(net: QNet, optimizer: torch.optim.Optimizer) -> AdamStep | None:
    """The optimiser's next step for the network's compiled TD pass to take, or None.

    Where ``optimizer`` is ``torch.optim.Adam`` on ``net.params`` alone, without weight decay,
    amsgrad or maximize, and ``net`` runs its im2col backend, the step is counted and its
    moments created (torch's own initial state) here, and the pass takes it with torch's
    rounding (``AdamStep``). Elsewhere torch's ``optimizer.step()`` takes it.
    """
    if not isinstance(optimizer, torch.optim.Adam) or len(optimizer.param_groups) != 1:
        return None
    group = optimizer.param_groups[0]
    plain = (
        not group["weight_decay"]
        and not group["amsgrad"]
        and not group["maximize"]
        and isinstance(group["lr"], float)
        and len(group["params"]) == 1
        and group["params"][0] is net.params
    )
    if not plain or net.backend_for(net.params.device) != "im2col":
        return None
    state = optimizer.state[net.params]
    if not state:
        state["step"] = torch.tensor(0.0)
        state["exp_avg"] = torch.zeros_like(net.params, memory_format=torch.preserve_format)
        state["exp_avg_sq"] = torch.zeros_like(net.params, memory_format=torch.preserve_format)
    state["step"] += 1
    beta1, beta2 = group["betas"]
    return AdamStep(
        exp_avg=state["exp_avg"],
        exp_avg_sq=state["exp_avg_sq"],
        lr=group["lr"],
        beta1=float(beta1),
        beta2=float(beta2),
        eps=float(group["eps"]),
        t=int(state["step"]),
    )


def r_learning_gradient(
    net: QNet,
    batch: TensorBatch,
    q_next_online: Tensor,
    q_next_target: Tensor,
    rho: Tensor,
    config: RLearningConfig,
    meanwhile: Callable[[], None] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
) -> TdGradient:
    """Lines 8-10 of Algorithm 1 up to the gradient, for every member at once.

    Args:
        net: the online network.
        batch: the drawn transitions (line 7).
        q_next_online: (K, B, H*W) ``Q(s', .; theta)``, see ``next_state_values``.
        q_next_target: (K, B, H*W) ``Q(s', .; theta^-)``.
        rho: (K,) current average-reward estimates.
        config: reward mode.
        meanwhile: work independent of the network (the next decisions' world steps) to run
            while the network's pass runs (``QNet.td_gradient``), or None.
        optimizer: the optimiser of ``net.params``, to step in the network's pass where it
            can (``compiled_adam_step``; ``r_learning_step`` then leaves it), or None.
    """
    targets = double_q_targets(
        config.reward,
        batch.rewards,
        batch.detections,
        batch.durations_s,
        rho.detach(),
        q_next_online.detach(),
        q_next_target.detach(),
        batch.next_free,
    )
    adam = None if optimizer is None else compiled_adam_step(net, optimizer)
    q, td, grad = net.td_gradient(batch.obs, batch.actions, targets, meanwhile, adam)
    return TdGradient(q=q, td_errors=td, grad=grad, stepped=adam is not None)


def r_learning_step(
    net: QNet,
    target_params: Tensor,
    optimizer: torch.optim.Optimizer,
    batch: TensorBatch,
    gradient: TdGradient,
    rho: Tensor,
    step: int,
    config: RLearningConfig,
) -> UpdateResult:
    """Lines 10-15 of Algorithm 1 from the gradient: the parameter step, rho and tau.

    Args:
        net: the online network (its parameters take one optimiser step).
        target_params: (K, P) target parameters (overwritten by theta when ``step`` is a
            multiple of ``config.target_sync_steps``).
        optimizer: the optimiser of ``net.params``.
        batch: the drawn transitions (line 7).
        gradient: ``r_learning_gradient`` of the batch.
        rho: (K,) current average-reward estimates (not modified).
        step: the training step t (1-based) this update belongs to.
        config: reward mode, delta, rho step size and tau.

    Returns:
        Loss, new rho, TD errors and the near-greedy entries.
    """
    q, td = gradient.q, gradient.td_errors
    loss = td.square().mean(dim=1)
    # Line 10's gradient step on the sum of the members' losses.
    net.params.grad = gradient.grad
    if not gradient.stepped:
        optimizer.step()
    with torch.no_grad():
        q_taken = q.gather(-1, batch.actions.unsqueeze(-1)).squeeze(-1)
        q_best = masked_max(q, batch.free)
        near_greedy = (q_taken - q_best).abs() < config.delta
        new_rho, _ = rho_update(
            config.reward,
            rho.detach(),
            td,
            near_greedy,
            batch.detections,
            batch.durations_s,
            config.rho_step,
        )
        if step % config.target_sync_steps == 0:
            target_params.copy_(net.params)
    return UpdateResult(loss=loss, rho=new_rho, td_errors=td, near_greedy=near_greedy)


def r_learning_update(
    net: QNet,
    target_params: Tensor,
    optimizer: torch.optim.Optimizer,
    batch: TensorBatch,
    q_next_online: Tensor,
    q_next_target: Tensor,
    rho: Tensor,
    step: int,
    config: RLearningConfig,
) -> UpdateResult:
    """Lines 8-15 of Algorithm 1 on a drawn batch, for every member at once.

    ``r_learning_gradient`` then ``r_learning_step`` (the trainer runs other work between and
    during them; see ``GroupTrainer``). The arguments are theirs: ``q_next_online`` and
    ``q_next_target`` go to ``r_learning_gradient``, the rest as ``r_learning_step`` takes them.

    Returns:
        Loss, new rho, TD errors and the near-greedy entries.
    """
    gradient = r_learning_gradient(net, batch, q_next_online, q_next_target, rho, config)
    return r_learning_step(net, target_params, optimizer, batch, gradient, rho, step, config)


# -- the greedy agent -----------------------------------------------------------------------------


class DpsMaxAgent:
    """The learned policy: the free cell with the highest Q-value (the shared agent interface).

    Args:
        net: the Q-network.
        params: (1, P) parameters to use (default: ``net``'s own, which must be one member).

    Raises:
        RLearningError: several members and no ``params`` to pick one.
    """

    name = "dps-max"

    def __init__(self, net: QNet, params: Tensor | None = None) -> None:
        if params is None and net.members != 1:
            raise RLearningError(f"the network has {net.members} members: say which to use")
        self.net = net
        self.params = params if params is not None else net.params.detach()
        self.device = self.params.device

    @classmethod
    def from_policy(cls, world: Any, policy: Policy, device: str = "cpu") -> DpsMaxAgent:
        """The agent of a loaded policy file, for ``world``.

        Raises:
            CheckpointMismatchError: the policy was trained for another world.
        """
        check_fits(policy.metadata, world)
        return cls(policy.network(device))

    def q_values(self, obs: np.ndarray) -> Tensor:
        """(H*W,) Q-values of the observation ``obs`` (C, H, W)."""
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)[None, None]
        with torch.no_grad():
            return self.net(x, self.params)[0, 0]

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Nothing to forget: the policy depends on the observation only."""

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The valid goal cell with the highest Q-value."""
        free = torch.as_tensor(info["action_mask"], dtype=torch.bool, device=self.device)
        return int(masked_argmax(self.q_values(obs), free))

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Learns nothing (learning happens in ``GroupTrainer``)."""


# -- progress -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class ProgressStats:
    """A progress report.

    Attributes:
        steps: training steps done (per instance).
        steps_per_s: training steps per second since the previous report, summed over the
            instances training.
        training: instances still training.
        last_dps: DPS of each training instance's last evaluation (NaN before the first).
        rho: each training instance's rho.
        evaluated: whether this report follows an evaluation.
    """

    steps: int
    steps_per_s: float
    training: int
    last_dps: tuple[float, ...]
    rho: tuple[float, ...]
    evaluated: bool


class Progress(Protocol):
    """Receives progress reports from a trainer (whoever made it closes it)."""

    def report(self, stats: ProgressStats) -> None:
        """Shows one report."""
        ...


def _mean(values: tuple[float, ...]) -> float:
    finite = [v for v in values if math.isfinite(v)]
    return sum(finite) / len(finite) if finite else math.nan


def format_stats(stats: ProgressStats) -> str:
    """One line: steps, steps/s, last evaluation DPS and rho (means over a group)."""
    group = f" (mean of {stats.training})" if stats.training > 1 else ""
    return (
        f"step {stats.steps:,} | {stats.steps_per_s:,.0f} steps/s | "
        f"DPS {_mean(stats.last_dps):.4f} | rho {_mean(stats.rho):.4f}{group}"
    )


class ConsoleProgress:
    """A tqdm bar on a terminal; plain lines otherwise (one per evaluation, one per minute).

    Args:
        stream: where to write (default: standard error).
        total_steps: the step cap, for the bar.
        line_interval_s: least seconds between plain lines that follow no evaluation.
    """

    def __init__(
        self,
        stream: TextIO | None = None,
        total_steps: int | None = None,
        line_interval_s: float = 60.0,
    ) -> None:
        self.stream = stream if stream is not None else sys.stderr
        self.line_interval_s = line_interval_s
        self._last_line = -math.inf
        is_tty = hasattr(self.stream, "isatty") and self.stream.isatty()
        self._bar = tqdm(total=total_steps, file=self.stream, unit="step") if is_tty else None

    def report(self, stats: ProgressStats) -> None:
        """Moves the bar, or writes a line when due."""
        if self._bar is not None:
            self._bar.update(stats.steps - self._bar.n)
            self._bar.set_postfix_str(
                f"DPS {_mean(stats.last_dps):.4f} rho {_mean(stats.rho):.4f}", refresh=False
            )
            return
        now = time.monotonic()
        if stats.evaluated or now - self._last_line >= self.line_interval_s:
            self._last_line = now
            print(format_stats(stats), file=self.stream, flush=True)

    def close(self) -> None:
        """Closes the bar."""
        if self._bar is not None:
            self._bar.close()


# -- training -------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Evaluation:
    """One greedy evaluation during training.

    Attributes:
        step: training steps done.
        dps: detections per second of the evaluation run.
        rho: rho at that point.
    """

    step: int
    dps: float
    rho: float


@dataclass(frozen=True)
class TrainResult:
    """How a training ended.

    Attributes:
        policy_path: the policy file (the best evaluation's weights).
        best_dps: the best evaluation DPS.
        best_step: training steps when the best weights were taken.
        steps: training steps done.
        evaluations: every evaluation, in order.
        stopped_early: DPS stopped improving (else ``max_steps`` was reached).
        resumed_from_step: the step a resume state restarted the run from (None: fresh run).
    """

    policy_path: Path
    best_dps: float
    best_step: int
    steps: int
    evaluations: tuple[Evaluation, ...]
    stopped_early: bool
    resumed_from_step: int | None


class _Instance:
    """One policy being trained: its worlds, replay buffer, random stream and bookkeeping."""

    def __init__(self, config: RLearningConfig, policy_path: Path) -> None:
        self.config = config
        self.policy_path = policy_path
        self.world = config.world.make()
        self.eval_world = config.world.make()
        self.identity = world_identity(self.world)
        self.rng = np.random.default_rng([config.seed, _TRAIN_STREAM])
        self.buffer = ReplayBuffer(
            config.buffer_size,
            self.identity.grid_shape,
            self.identity.channels,
            obs_capacity=config.buffer_size + config.buffer_size // config.decisions_per_reset + 2,
            dtype=REPLAY_DTYPES[config.replay_dtype],
        )
        self.free_cells = np.asarray(self.world.free_cells)
        self.segments = 0
        self.segment_step = 0
        self.obs: np.ndarray = np.zeros(0)
        self.info: dict[str, Any] = {}
        self.evaluations: list[Evaluation] = []
        self.best_dps = -math.inf
        self.best_step = 0
        self.evals_since_best = 0
        self.finished = False
        self.stopped_early = False
        self.steps = 0

    def begin_segment(self) -> None:
        """Resets the world to a random free cell (a new run of ``decisions_per_reset``)."""
        seed = _derive_seed(self.config.seed, _SEGMENT_STREAM, self.segments)
        start = int(self.free_cells[self.rng.integers(self.free_cells.size)])
        self.obs, self.info = self.world.reset(seed=seed, options={"start_cell": start})
        self.buffer.begin(self.obs, self.info["action_mask"])
        self.segments += 1
        self.segment_step = 0

    def act_and_store(self, greedy_action: int, epsilon: float) -> None:
        """Line 5 (epsilon-greedy around ``greedy_action``) and line 6."""
        if self.rng.random() < epsilon:
            valid = np.flatnonzero(self.info["action_mask"])
            action = int(valid[self.rng.integers(valid.size)])
        else:
            action = greedy_action
        obs, reward, _, _, info = self.world.step(action)
        self.buffer.add(
            action, reward, info["detections"], info["duration_s"], obs, info["action_mask"]
        )
        self.obs, self.info = obs, info
        self.segment_step += 1
        if self.segment_step == self.config.decisions_per_reset:
            self.segment_step = 0

    def world_details(self) -> dict[str, Any]:
        """How the world was built (for the policy metadata)."""
        return self.config.world.details(self.world)

    def result(self, resumed_from_step: int | None) -> TrainResult:
        """The instance's outcome so far."""
        return TrainResult(
            policy_path=self.policy_path,
            best_dps=self.best_dps,
            best_step=self.best_step,
            steps=self.steps,
            evaluations=tuple(self.evaluations),
            stopped_early=self.stopped_early,
            resumed_from_step=resumed_from_step,
        )


@dataclass(frozen=True)
class _Draw:
    """The start of a training step.

    Attributes:
        free_now: (K, H*W) bool free cells of the members' current states.
        inputs: (K, 1 + B, C, H, W) the current states, then the batch's next states (the
            network's line 5 and line 8 inputs); (K, 1, C, H, W) before learning starts.
        batch: line 7's transitions, or None before learning starts.
        q_values: ``(Q(inputs; theta), Q(inputs; theta^-))``, each (K, 1 + B, H*W), where
            already computed, else None.
    """

    free_now: Tensor
    inputs: Tensor
    batch: TensorBatch | None
    q_values: tuple[Tensor, Tensor] | None = None


class GroupTrainer:
    """Trains K instances in lockstep, their K networks evaluated as one ``QNet`` call.

    The instances may differ in world and seed only; every other setting is shared.

    Args:
        configs: one config per instance.
        policy_paths: one policy file per instance (the resume state goes beside the first).
        command: the exact command line, recorded in the policy files.
        progress: where progress goes (None: nowhere).

    Raises:
        RLearningError: mismatched settings, worlds of different shapes, or repeated paths.
    """

    def __init__(
        self,
        configs: Sequence[RLearningConfig],
        policy_paths: Sequence[str | Path],
        command: str = "",
        progress: Progress | None = None,
    ) -> None:
        if not configs or len(configs) != len(policy_paths):
            raise RLearningError(
                f"need one policy path per config, got {len(configs)} configs and "
                f"{len(policy_paths)} paths"
            )
        paths = [Path(p) for p in policy_paths]
        if len({p.resolve() for p in paths}) != len(paths):
            raise RLearningError("every instance needs its own policy path")
        shared = configs[0].shared_part()
        for config in configs[1:]:
            if config.shared_part() != shared:
                raise RLearningError("instances trained together may differ only in world and seed")
        self.config = configs[0]
        self.command = command
        self.progress = progress
        self.device = torch.device(self.config.device)
        self.instances = [_Instance(c, p) for c, p in zip(configs, paths, strict=True)]
        identity = self.instances[0].identity
        for inst in self.instances[1:]:
            if (inst.identity.grid_shape, inst.identity.channels) != (
                identity.grid_shape,
                identity.channels,
            ):
                raise RLearningError("instances trained together need the same grid and channels")
        self.grid_shape, self.channels = identity.grid_shape, identity.channels
        self.net = self._make_net(seeds=[c.seed for c in configs])
        self.target = self.net.params.detach().clone()
        self.optimizer = self._new_optimizer()
        self.rho = torch.zeros(len(configs), device=self.device)
        self.members = list(self.instances)
        self.step = 0
        self.resume_path = paths[0].with_name(paths[0].name + ".resume")
        self.resumed_from_step: int | None = None

    def _make_net(self, seeds: Sequence[int] = (), params: Tensor | None = None) -> QNet:
        """The group's network: initialised from ``seeds``, or holding ``params`` (K, P)."""
        cfg = self.config
        net = QNet(
            self.grid_shape,
            self.channels,
            None if cfg.network == "auto" else cfg.network,
            seeds=seeds if params is None else [0] * params.shape[0],
            backend=None if cfg.backend == "auto" else cfg.backend,
            channels_last=cfg.channels_last,
            threads=cfg.threads,
        ).to(self.device)
        if params is not None:
            with torch.no_grad():
                net.params.copy_(params)
        return net

    @contextmanager
    def cpu_threads(self) -> Iterator[None]:
        """Torch's CPU threads while training: ``config.threads``, restored afterwards.

        Where the network runs its compiled backend (which takes ``config.threads`` threads
        itself), torch gets one: its remaining operations are too small to share out, and its
        idle threads would spin on the cores the network's threads need.
        """
        previous = torch.get_num_threads()
        compiled = self.net.backend_for(self.device) == "im2col"
        torch.set_num_threads(1 if compiled else self.config.threads)
        try:
            yield
        finally:
            torch.set_num_threads(previous)

    def _new_optimizer(self) -> torch.optim.Adam:
        # The fused kernel: one pass over the parameters (several times faster on a CPU).
        return torch.optim.Adam([self.net.params], lr=self.config.learning_rate, fused=True)

    # -- one training step ----------------------------------------------------------------------

    def train_steps(self, n_steps: int) -> None:
        """Runs ``n_steps`` training steps of every training instance (no evaluation).

        Each step's draw for the next step is made while its update runs (after its world
        steps, in the same order as without), so nothing is left drawn between calls.
        """
        if n_steps <= 0:
            return
        draw = self._draw()
        for remaining in range(n_steps - 1, -1, -1):
            next_draw = self._step(draw, draw_next=remaining > 0)
            if next_draw is None:
                return
            draw = next_draw

    def _draw(self) -> _Draw:
        """The start of a step: new segments where due, then line 7's batch once learning."""
        cfg = self.config
        members = self.members
        for inst in members:
            if inst.segment_step == 0:
                inst.begin_segment()
        free_now = torch.from_numpy(np.stack([inst.info["action_mask"] for inst in members]))
        if len(members[0].buffer) < cfg.learning_starts:
            obs_now = torch.from_numpy(np.stack([inst.obs for inst in members]))
            return _Draw(free_now, obs_now[:, None], None)
        # Decoded straight into the network's inputs: row k holds member k's current state
        # (for line 5), then the next states of its batch (for line 8).
        lead = (len(members), cfg.batch_size)
        inputs = np.empty((lead[0], lead[1] + 1, self.channels, *self.grid_shape), np.float32)
        arrays = ReplayBatch.empty(lead, self.channels, self.grid_shape, inputs[:, 1:])
        for k, inst in enumerate(members):
            inputs[k, 0] = inst.obs
            inst.buffer.sample(inst.rng, cfg.batch_size, arrays.member(k))
        network_inputs = torch.from_numpy(inputs).to(self.device)
        batch = TensorBatch.from_arrays(
            arrays, self.device, {"next_obs": network_inputs[:, 1:]}
        )
        return _Draw(free_now, network_inputs, batch)

    def _step(self, draw: _Draw, draw_next: bool) -> _Draw | None:
        """One training step from its draw; returns the next step's draw if ``draw_next``.

        Python work runs while a network pass runs on the other threads: the greedy
        actions, the worlds' steps and the next step's draw during the update's TD pass, and
        rho and tau during the next step's pass of the online and target networks (where the
        TD pass took the optimiser's step and the step does not sync the target network;
        elsewhere that pass runs at the start of the next step). Every result is the same as
        one thing at a time.
        """
        cfg = self.config
        members = self.members
        if draw.batch is None:
            with torch.no_grad():
                q_now = self.net(draw.inputs.to(self.device))[:, 0]
        else:
            q_online, q_target = draw.q_values or next_state_values(
                self.net, self.target, draw.inputs
            )
            q_now = q_online[:, 0]
        epsilon = cfg.epsilon(self.step)
        self.step += 1
        drawn: list[_Draw] = []

        def act() -> None:
            # Lines 5-6 of every member, then the next step's start: neither uses the network.
            greedy = masked_argmax(q_now, draw.free_now.to(self.device)).tolist()
            for inst, action in zip(members, greedy, strict=True):
                inst.act_and_store(action, epsilon)
            if draw_next:
                drawn.append(self._draw())

        batch = draw.batch
        if batch is None:
            act()
        else:
            gradient = r_learning_gradient(
                self.net,
                batch,
                q_online[:, 1:],
                q_target[:, 1:],
                self.rho,
                cfg,
                meanwhile=act,
                optimizer=self.optimizer,
            )
            results: list[UpdateResult] = []

            def step_parameters() -> None:
                results.append(
                    r_learning_step(
                        self.net,
                        self.target,
                        self.optimizer,
                        batch,
                        gradient,
                        self.rho,
                        self.step,
                        cfg,
                    )
                )

            # The next step's network pass needs theta after this step (taken in the TD pass
            # where it could be) and theta^- after this step's sync.
            syncs = self.step % cfg.target_sync_steps == 0
            if drawn and drawn[0].batch is not None and gradient.stepped and not syncs:
                drawn[0] = replace(
                    drawn[0],
                    q_values=next_state_values(
                        self.net, self.target, drawn[0].inputs, step_parameters
                    ),
                )
            else:
                step_parameters()
            self.rho = results[0].rho
        for inst in members:
            inst.steps = self.step
        return drawn[0] if drawn else None

    # -- the whole protocol ---------------------------------------------------------------------

    def run(self) -> list[TrainResult]:
        """Trains until every instance stopped (or resumes a killed run first).

        Returns:
            One result per instance, in the order given.
        """
        cfg = self.config
        with self.cpu_threads():
            if self.resume_path.exists():
                self._load_resume_state()
            last_time, last_step = time.perf_counter(), self.step
            while self.members:
                next_eval = (self.step // cfg.eval_interval_steps + 1) * cfg.eval_interval_steps
                while self.step < next_eval:
                    chunk = min(
                        cfg.report_every_steps - self.step % cfg.report_every_steps,
                        next_eval - self.step,
                    )
                    self.train_steps(chunk)
                    if self.step < next_eval:
                        last_time, last_step = self._report(last_time, last_step, False)
                self._evaluate()
                self._save_resume_state()
                last_time, last_step = self._report(last_time, last_step, True)
                self._drop_finished()
            self.resume_path.unlink(missing_ok=True)
        return [inst.result(self.resumed_from_step) for inst in self.instances]

    def _report(self, last_time: float, last_step: int, evaluated: bool) -> tuple[float, int]:
        now = time.perf_counter()
        if self.progress is not None:
            members = self.members
            rate = (self.step - last_step) * len(members) / max(now - last_time, 1e-9)
            self.progress.report(
                ProgressStats(
                    steps=self.step,
                    steps_per_s=rate,
                    training=len(members),
                    last_dps=tuple(
                        inst.evaluations[-1].dps if inst.evaluations else math.nan
                        for inst in members
                    ),
                    rho=tuple(float(self.rho[k]) for k in range(len(self.members))),
                    evaluated=evaluated,
                )
            )
        return now, self.step

    def _evaluate(self) -> None:
        cfg = self.config
        for k, inst in enumerate(self.members):
            params = self.net.params.detach()[k : k + 1]
            agent = DpsMaxAgent(self.net, params)
            seed = _derive_seed(inst.config.seed, _EVAL_STREAM, len(inst.evaluations))
            measure = evaluate(inst.eval_world, agent, seed=seed, steps_s=cfg.eval_duration_s)
            rho = float(self.rho[k])
            inst.evaluations.append(Evaluation(step=self.step, dps=measure.dps, rho=rho))
            if measure.dps > inst.best_dps:
                inst.best_dps, inst.best_step, inst.evals_since_best = measure.dps, self.step, 0
                save_policy(inst.policy_path, params[0], self._metadata(inst, measure.dps, rho))
            else:
                inst.evals_since_best += 1
            if inst.evals_since_best >= cfg.patience:
                inst.finished, inst.stopped_early = True, True
            elif self.step >= cfg.max_steps:
                inst.finished = True

    def _metadata(self, inst: _Instance, dps: float, rho: float) -> PolicyMetadata:
        return PolicyMetadata(
            world=inst.identity,
            network=network_to_dict(self.net.config),
            reward_mode=self.config.reward,
            training_steps=self.step,
            eval_dps=dps,
            rho=rho,
            package_version=__version__,
            command=self.command,
            world_details=inst.world_details(),
        )

    def _drop_finished(self) -> None:
        keep = [k for k, inst in enumerate(self.members) if not inst.finished]
        if len(keep) == len(self.members):
            return
        self.members = [self.members[k] for k in keep]
        if not keep:
            return
        rows = torch.tensor(keep, device=self.device)
        old_state = self.optimizer.state.get(self.net.params)
        self.net = self._make_net(params=self.net.params.detach()[rows])
        self.target = self.target[rows].clone()
        self.rho = self.rho[rows].clone()
        self.optimizer = self._new_optimizer()
        if old_state:
            self.optimizer.state[self.net.params] = {
                "step": old_state["step"].clone(),
                "exp_avg": old_state["exp_avg"][rows].clone(),
                "exp_avg_sq": old_state["exp_avg_sq"][rows].clone(),
            }

    # -- resume after a kill --------------------------------------------------------------------

    def _save_resume_state(self) -> None:
        adam = self.optimizer.state.get(self.net.params)
        member_row = {id(inst): k for k, inst in enumerate(self.members)}
        records = []
        for inst in self.instances:
            record: dict[str, Any] = {
                "policy_path": str(inst.policy_path),
                "config": json.dumps(asdict(inst.config), sort_keys=True),
                "finished": inst.finished,
                "stopped_early": inst.stopped_early,
                "steps": inst.steps,
                "evaluations": torch.tensor(
                    [[e.step, e.dps, e.rho] for e in inst.evaluations], dtype=torch.float64
                ).reshape(-1, 3),
                "best_dps": inst.best_dps,
                "best_step": inst.best_step,
                "evals_since_best": inst.evals_since_best,
            }
            k = member_row.get(id(inst))
            if k is not None and not inst.finished:
                record.update(
                    {
                        "segments": inst.segments,
                        "rng": json.dumps(inst.rng.bit_generator.state),
                        "buffer": inst.buffer.state_dict(),
                        "params": self.net.params.detach()[k].cpu().clone(),
                        "target": self.target[k].cpu().clone(),
                        "rho": float(self.rho[k]),
                        "exp_avg": None if not adam else adam["exp_avg"][k].cpu().clone(),
                        "exp_avg_sq": None if not adam else adam["exp_avg_sq"][k].cpu().clone(),
                    }
                )
            records.append(record)
        atomic_torch_save(
            {
                "format": RESUME_FORMAT,
                "format_version": RESUME_FORMAT_VERSION,
                "step": self.step,
                "adam_step": None if not adam else float(adam["step"]),
                "instances": records,
            },
            self.resume_path,
        )

    def _load_resume_state(self) -> None:
        path = self.resume_path
        try:
            state = torch.load(path, map_location="cpu", weights_only=True)
        except Exception as exc:  # a corrupt file: torch raises many types
            raise RLearningError(
                f"resume state {path} cannot be read ({type(exc).__name__}); delete it to "
                "start over"
            ) from None
        if (
            not isinstance(state, dict)
            or state.get("format") != RESUME_FORMAT
            or (state.get("format_version") != RESUME_FORMAT_VERSION)
        ):
            raise RLearningError(f"{path} is not a resume state of this version; delete it")
        records = state["instances"]
        if len(records) != len(self.instances) or any(
            r["policy_path"] != str(inst.policy_path)
            or r["config"] != json.dumps(asdict(inst.config), sort_keys=True)
            for r, inst in zip(records, self.instances, strict=False)
        ):
            raise RLearningError(
                f"resume state {path} was written by another training command; rerun that "
                "command or delete the file to start over"
            )
        self.step = int(state["step"])
        self.resumed_from_step = self.step
        for inst, record in zip(self.instances, records, strict=True):
            inst.finished = bool(record["finished"])
            inst.stopped_early = bool(record["stopped_early"])
            inst.steps = int(record["steps"])
            inst.evaluations = [
                Evaluation(step=int(s), dps=float(d), rho=float(r))
                for s, d, r in record["evaluations"].tolist()
            ]
            inst.best_dps = float(record["best_dps"])
            inst.best_step = int(record["best_step"])
            inst.evals_since_best = int(record["evals_since_best"])
        self.members = [inst for inst in self.instances if not inst.finished]
        if not self.members:
            return
        live = [r for r in records if not r["finished"]]
        for inst, record in zip(self.members, live, strict=True):
            inst.segments = int(record["segments"])
            inst.segment_step = 0
            inst.rng.bit_generator.state = json.loads(record["rng"])
            inst.buffer.load_state_dict(record["buffer"])
        self.net = self._make_net(params=torch.stack([r["params"] for r in live]).to(self.device))
        self.target = torch.stack([r["target"] for r in live]).to(self.device)
        self.rho = torch.tensor([r["rho"] for r in live], device=self.device)
        self.optimizer = self._new_optimizer()
        if state["adam_step"] is not None:
            self.optimizer.state[self.net.params] = {
                "step": torch.tensor(state["adam_step"], dtype=torch.float32, device=self.device),
                "exp_avg": torch.stack([r["exp_avg"] for r in live]).to(self.device),
                "exp_avg_sq": torch.stack([r["exp_avg_sq"] for r in live]).to(self.device),
            }


def train_many(
    configs: Sequence[RLearningConfig],
    policy_paths: Sequence[str | Path],
    command: str = "",
    progress: Progress | None = None,
) -> list[TrainResult]:
    """Trains several instances together in one batched network (see ``GroupTrainer``)."""
    return GroupTrainer(configs, policy_paths, command=command, progress=progress).run()


def train(
    config: RLearningConfig,
    out_path: str | Path,
    command: str = "",
    progress: Progress | None = None,
) -> TrainResult:
    """Trains one DPS-max policy by the protocol of the module docstring.

    Args:
        config: the settings.
        out_path: the policy file to write (the best evaluation's weights).
        command: the exact command line, recorded in the policy file.
        progress: where progress goes (``ConsoleProgress()`` for a terminal; None: nowhere).

    Returns:
        How training ended.
    """
    return train_many([config], [out_path], command=command, progress=progress)[0]
