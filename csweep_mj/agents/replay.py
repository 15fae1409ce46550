"""The replay buffer ``D`` of Deep R-learning (Algorithm 1, lines 1, 6 and 7).

``ReplayBuffer`` keeps transitions ``(s_t, a_t, r_t, s_t+1)`` with compactly stored
observations (line 1's empty buffer, line 6's store); ``ReplayBuffer.sample`` draws line 7's
batch as a ``ReplayBatch`` of numpy arrays, and ``TensorBatch`` holds K members' batches as
tensors for the update rule (``csweep_mj.agents.r_learning``).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, fields
from typing import Any

import numpy as np
import torch
from torch import Tensor

from csweep_mj.agents.errors import RLearningError
from csweep_mj.core.world import OBSTACLE_CHANNEL, ROBOT_CHANNEL
from csweep_mj.extensions import compiled

_replay_kernels = compiled("csweep_mj.agents._replay_kernels")
"""The compiled decoder (``_replay_kernels.c``), or None: numpy decodes the same values."""

REPLAY_DTYPES: dict[str, type] = {"float32": np.float32, "float16": np.float16}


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
        rate_maps: (B, H*W) float32 the auxiliary targets of ``s_j`` (beyond the paper: the
            world's ``event_rate_map``), or None for a buffer without them.
    """

    obs: np.ndarray
    actions: np.ndarray
    rewards: np.ndarray
    detections: np.ndarray
    durations_s: np.ndarray
    next_obs: np.ndarray
    free: np.ndarray
    next_free: np.ndarray
    rate_maps: np.ndarray | None = None

    @classmethod
    def empty(
        cls,
        lead: tuple[int, ...],
        channels: int,
        grid_shape: tuple[int, int],
        next_obs: np.ndarray | None = None,
        rate_maps: bool = False,
    ) -> ReplayBatch:
        """Arrays to draw into: one batch (``lead = (B,)``) or K members' (``(K, B)``).

        Args:
            lead: the leading shape of every field.
            channels, grid_shape: of the observations.
            next_obs: the ``next_obs`` array where it must live elsewhere (a view of the
                network's input array), or None for a new one.
            rate_maps: whether to draw the auxiliary targets too.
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
            rate_maps=np.empty((*lead, cells), dtype=np.float32) if rate_maps else None,
        )

    def member(self, k: int) -> ReplayBatch:
        """Member ``k``'s batch of a K-member one: views of row ``k`` of every field."""
        return ReplayBatch(
            *(
                None if getattr(self, f.name) is None else getattr(self, f.name)[k]
                for f in fields(ReplayBatch)
            )
        )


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
        rate_maps: keep each state's auxiliary target map (beyond the paper), a part of its
            static part (it follows the furniture layout, as the obstacle grid does).
    """

    def __init__(
        self,
        capacity: int,
        grid_shape: tuple[int, int],
        channels: int,
        obs_capacity: int | None = None,
        dtype: type = np.float32,
        rate_maps: bool = False,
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
        self._robot_free = np.ones(self.obs_capacity, dtype=bool)
        """Whether each state's robot cell was a valid action: the static mask holds that cell
        as valid, so a mask that leaves out the robot's own cell (a world without the wait
        action) needs no static part per robot cell."""
        self._obs_id = np.zeros(capacity, dtype=np.int64)
        self._next_id = np.zeros(capacity, dtype=np.int64)
        self._action = np.zeros(capacity, dtype=np.int64)
        self._reward = np.zeros(capacity, dtype=np.float32)
        self._detections = np.zeros(capacity, dtype=np.float32)
        self._duration = np.zeros(capacity, dtype=np.float32)
        self._static_obstacles = np.zeros((0, n_cells), dtype=np.float32)
        """The distinct obstacle grids, in rows ``[0, len(_static_keys))`` of a store that
        doubles when full (appending one per distinct map stays linear over thousands)."""
        self._static_free = np.zeros((0, n_cells), dtype=bool)
        self._static_rate = np.zeros((0, n_cells), dtype=np.float32) if rate_maps else None
        self._static_keys: dict[bytes, int] = {}
        self._n_obs = 0
        self._n_transitions = 0
        self._tail = 0
        self._current = -1

    @classmethod
    def from_arrays(
        cls,
        grid_shape: tuple[int, int],
        *,
        static_obstacles: np.ndarray,
        static_free: np.ndarray,
        static_id: np.ndarray,
        robot: np.ndarray,
        dynamic: np.ndarray,
        obs_id: np.ndarray,
        next_id: np.ndarray,
        action: np.ndarray,
        reward: np.ndarray,
        detections: np.ndarray,
        duration_s: np.ndarray,
        spare_transitions: int = 0,
        spare_states: int = 0,
    ) -> ReplayBuffer:
        """A buffer holding the given states and transitions (data collected before), with room
        for ``spare_transitions`` more (and ``spare_states`` more states) added later.

        Transitions need not form one chain: several may leave one state (relabelled data).

        Args:
            grid_shape: (H, W).
            static_obstacles: (G, H*W) float32 the distinct obstacle grids.
            static_free: (G, H*W) bool the action mask that goes with each.
            static_id: (N,) each state's static part.
            robot: (N,) each state's robot cell.
            dynamic: (N, C - 2, H*W) the states' other channels (float32 or float16).
            obs_id, next_id: (T,) each transition's state and next state.
            action, reward, detections, duration_s: (T,) the transitions' outcomes.
            spare_transitions: room for transitions ``add`` stores later (online data).
            spare_states: room for their states (one per ``add`` and one per ``begin``).

        Raises:
            RLearningError: arrays of inconsistent shapes, or an index out of range.
        """
        n_states, n = len(robot), len(action)
        n_cells = grid_shape[0] * grid_shape[1]
        if dynamic.ndim != 3 or dynamic.shape[0] != n_states or dynamic.shape[2] != n_cells:
            raise RLearningError(f"states of shape {dynamic.shape} do not fit {n_states} states")
        if static_obstacles.shape != static_free.shape or static_obstacles.shape[1:] != (n_cells,):
            raise RLearningError("the static grids do not fit the grid")
        ids_ok = (
            n >= 1
            and all(len(v) == n for v in (obs_id, next_id, reward, detections, duration_s))
            and np.all((obs_id >= 0) & (obs_id < n_states) & (next_id >= 0) & (next_id < n_states))
            and np.all((static_id >= 0) & (static_id < len(static_obstacles)))
            and np.all((robot >= 0) & (robot < n_cells))
            and np.all((action >= 0) & (action < n_cells))
        )
        if not ids_ok:
            raise RLearningError("transitions name states, cells or static grids out of range")
        buffer = cls(
            n + spare_transitions,
            grid_shape,
            dynamic.shape[1] + 2,
            max(n_states + spare_states, 2),
            dynamic.dtype.type,
        )
        buffer._dynamic[:n_states] = dynamic
        buffer._static_id[:n_states] = static_id
        buffer._robot[:n_states] = robot
        buffer._static_obstacles = np.ascontiguousarray(static_obstacles, dtype=np.float32)
        buffer._static_free = np.ascontiguousarray(static_free, dtype=bool)
        buffer._robot_free[:n_states] = buffer._static_free[static_id, robot]
        buffer._index_static()
        for name, values in (
            ("obs_id", obs_id),
            ("next_id", next_id),
            ("action", action),
            ("reward", reward),
            ("detections", detections),
            ("duration", duration_s),
        ):
            getattr(buffer, f"_{name}")[:n] = values
        buffer._n_obs, buffer._n_transitions = n_states, n
        return buffer

    def _saved(self, name: str) -> np.ndarray:
        """Array ``name`` as a resume file holds it (the static store's used rows only)."""
        array = getattr(self, f"_{name}")
        return array[: len(self._static_keys)] if name in _STATIC_STORE else array

    @property
    def _arrays(self) -> tuple[str, ...]:
        """The arrays of the buffer's state (``state_dict``)."""
        return _BUFFER_ARRAYS + (() if self._static_rate is None else ("static_rate",))

    def _derive_robot_free(self, slots: np.ndarray) -> None:
        """Sets the robot cell's validity of the states in ``slots`` from their static masks
        (a buffer state of before ``robot_free``, whose static masks are each state's own)."""
        if len(self._static_free) == 0:
            return
        slots = slots % self.obs_capacity
        static = self._static_id[slots]
        self._robot_free[slots] = self._static_free[static, self._robot[slots]]

    def _index_static(self) -> None:
        """Rebuilds the lookup of static parts (obstacle grid, mask, rate map) by their bytes."""
        rates = self._static_rate
        if rates is None:
            rates = [None] * len(self._static_free)
        self._static_keys = {
            _static_key(obstacles, free, rate): i
            for i, (obstacles, free, rate) in enumerate(
                zip(self._static_obstacles, self._static_free, rates, strict=True)
            )
        }

    @property
    def sizes(self) -> tuple[int, int]:
        """(states, transitions) stored so far, counting any overwritten."""
        return self._n_obs, self._n_transitions

    def suffix_state(self, sizes: tuple[int, int]) -> dict[str, Any]:
        """What was stored after the buffer held ``sizes`` (``sizes`` then), for a resume file
        that need not repeat the rest; nothing may have been overwritten since.

        Raises:
            RLearningError: the buffer has wrapped around, or holds less than ``sizes``.
        """
        n_obs, n_transitions = sizes
        if self._n_obs > self.obs_capacity or self._n_transitions > self.capacity:
            raise RLearningError("the replay buffer has wrapped around: no suffix to save")
        if n_obs > self._n_obs or n_transitions > self._n_transitions:
            raise RLearningError("the replay buffer holds less than the suffix's start")
        suffix = {
            name: torch.from_numpy(getattr(self, f"_{name}")[start:end].copy())
            for names, start, end in (
                (_STATE_ARRAYS, n_obs, self._n_obs),
                (_TRANSITION_ARRAYS, n_transitions, self._n_transitions),
            )
            for name in names
        }
        static = {
            name: torch.from_numpy(self._saved(name).copy())
            for name in self._arrays
            if name in _STATIC_STORE
        }
        return {
            **suffix,
            **static,
            "counters": torch.tensor([n_obs, n_transitions, self._current]),
        }

    def load_suffix_state(self, state: dict[str, Any]) -> None:
        """Adds ``suffix_state`` output to a buffer that holds what that buffer held first.

        Raises:
            RLearningError: the buffer holds something else, or the suffix does not fit.
        """
        n_obs, n_transitions, current = (int(v) for v in state["counters"].tolist())
        if (n_obs, n_transitions) != self.sizes:
            raise RLearningError(
                f"the resume state's replay data starts after {n_obs} states and "
                f"{n_transitions} transitions, the buffer holds {self.sizes}"
            )
        added_obs, added = len(state["robot"]), len(state["action"])
        if n_obs + added_obs > self.obs_capacity or n_transitions + added > self.capacity:
            raise RLearningError("the resume state's replay data does not fit the buffer")
        for names, start, count in (
            (_STATE_ARRAYS, n_obs, added_obs),
            (_TRANSITION_ARRAYS, n_transitions, added),
        ):
            for name in names:
                if name in state:
                    getattr(self, f"_{name}")[start : start + count] = state[name].numpy()
                elif name != "robot_free":
                    raise RLearningError(f"the resume state's replay data has no {name}")
        for name in self._arrays:
            if name in _STATIC_STORE:
                if name not in state:
                    raise RLearningError(f"the resume state's replay data has no {name}")
                setattr(self, f"_{name}", state[name].numpy().copy())
        if "robot_free" not in state:
            self._derive_robot_free(np.arange(n_obs, n_obs + added_obs))
        self._index_static()
        self._n_obs, self._n_transitions = n_obs + added_obs, n_transitions + added
        self._current = current

    def action_cells(self) -> np.ndarray:
        """(H*W,) bool: the cells that some transition that can be drawn took as its action."""
        taken = self._action[np.arange(self._tail, self._n_transitions) % self.capacity]
        return np.bincount(taken, minlength=self.grid_shape[0] * self.grid_shape[1]) > 0

    def __len__(self) -> int:
        """Transitions that can be drawn."""
        return self._n_transitions - self._tail

    def begin(self, obs: np.ndarray, free: np.ndarray, rate_map: np.ndarray | None = None) -> None:
        """Notes the state a run starts from (after a reset), with its auxiliary target map
        (a buffer with ``rate_maps``)."""
        self._current = self._store_obs(obs, free, rate_map)

    def add(
        self,
        action: int,
        reward: float,
        detections: float,
        duration_s: float,
        next_obs: np.ndarray,
        next_free: np.ndarray,
        next_rate_map: np.ndarray | None = None,
    ) -> None:
        """Stores the transition from the current state by ``action`` to ``next_obs``, which
        becomes the current state.

        Raises:
            RLearningError: no ``begin`` yet.
        """
        self._current = self.add_branch(
            action, reward, detections, duration_s, next_obs, next_free, next_rate_map
        )

    def add_branch(
        self,
        action: int,
        reward: float,
        detections: float,
        duration_s: float,
        next_obs: np.ndarray,
        next_free: np.ndarray,
        next_rate_map: np.ndarray | None = None,
    ) -> int:
        """Stores a transition from the current state by ``action`` to ``next_obs``; the
        current state stays (another action tried from it: branching).

        Returns:
            The id of ``next_obs``'s stored state.

        Raises:
            RLearningError: no ``begin`` yet.
        """
        if self._current < 0:
            raise RLearningError("ReplayBuffer.add before begin: no current state")
        next_id = self._store_obs(next_obs, next_free, next_rate_map)
        self.add_between(self._current, next_id, action, reward, detections, duration_s)
        return next_id

    def add_state(
        self, obs: np.ndarray, free: np.ndarray, rate_map: np.ndarray | None = None
    ) -> int:
        """Stores a state for ``add_between`` (no transition yet) and returns its id."""
        return self._store_obs(obs, free, rate_map)

    def add_between(
        self,
        obs_id: int,
        next_id: int,
        action: int,
        reward: float,
        detections: float,
        duration_s: float,
    ) -> None:
        """Stores the transition from stored state ``obs_id`` by ``action`` to stored state
        ``next_id``, which need not follow it (beyond the paper: a team robot's transition from
        its decision to its next, ``csweep_mj.agents.own_transitions``). The states' ring must
        hold every state a kept transition names (``own_transitions.obs_capacity``)."""
        slot = self._n_transitions % self.capacity
        self._obs_id[slot] = obs_id
        self._next_id[slot] = next_id
        self._action[slot] = action
        self._reward[slot] = reward
        self._detections[slot] = detections
        self._duration[slot] = duration_s
        self._n_transitions += 1
        self._tail = max(self._tail, self._n_transitions - self.capacity)

    def _store_obs(
        self, obs: np.ndarray, free: np.ndarray, rate_map: np.ndarray | None = None
    ) -> int:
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
        free = np.array(free, dtype=bool).ravel()
        robot_free = bool(free[robot_cell])
        free[robot_cell] = True
        if (rate_map is None) != (self._static_rate is None):
            raise RLearningError("a buffer with rate maps takes one with every state, others none")
        if rate_map is not None:
            rate_map = np.ascontiguousarray(rate_map, dtype=np.float32).ravel()
        key = _static_key(obstacles, free, rate_map)
        static_id = self._static_keys.get(key)
        if static_id is None:
            static_id = len(self._static_keys)
            self._static_keys[key] = static_id
            if static_id == len(self._static_obstacles):
                self._static_obstacles = _doubled(self._static_obstacles)
                self._static_free = _doubled(self._static_free)
                if self._static_rate is not None:
                    self._static_rate = _doubled(self._static_rate)
            self._static_obstacles[static_id] = obstacles
            self._static_free[static_id] = free
            if self._static_rate is not None:
                self._static_rate[static_id] = rate_map
        obs_id = self._n_obs
        slot = obs_id % self.obs_capacity
        self._static_id[slot] = static_id
        self._robot[slot] = robot_cell
        self._robot_free[slot] = robot_free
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
        cells = self.grid_shape[0] * self.grid_shape[1]
        if _replay_kernels is not None:
            _replay_kernels.decode(
                out,
                self.channels,
                cells,
                self._static_obstacles,
                self._static_id,
                self._robot,
                self._dynamic,
                int(self._dynamic.dtype == np.float16),
                slots,
            )
        else:  # the same values: float16 widens exactly
            flat = out.reshape(n, self.channels, cells)
            flat[:, 0] = self._static_obstacles[static]
            flat[:, 1] = 0.0
            flat[np.arange(n), 1, self._robot[slots]] = 1.0
            flat[:, 2:] = self._dynamic[slots].reshape(n, self.channels - 2, cells)
        self._take(self._static_free, static, free_out)
        free_out[np.arange(n), self._robot[slots]] = self._robot_free[slots]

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
            with_rates = self._static_rate is not None
            out = ReplayBatch.empty(
                (batch_size,), self.channels, self.grid_shape, rate_maps=with_rates
            )
        rows = (self._tail + rng.integers(0, len(self), size=batch_size)) % self.capacity
        self._decode(self._obs_id[rows], out.obs, out.free)
        if self._static_rate is not None and out.rate_maps is not None:
            static = self._static_id[self._obs_id[rows] % self.obs_capacity]
            self._take(self._static_rate, static, out.rate_maps)
        self._decode(self._next_id[rows], out.next_obs, out.next_free)
        self._take(self._action, rows, out.actions)
        self._take(self._reward, rows, out.rewards)
        self._take(self._detections, rows, out.detections)
        self._take(self._duration, rows, out.durations_s)
        return out

    def state_dict(self) -> dict[str, Any]:
        """The buffer's contents as tensors and numbers (for the resume file)."""
        arrays = {
            name: torch.from_numpy(self._saved(name).copy()) for name in self._arrays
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
        for name in self._arrays:
            if name == "robot_free" and name not in state:
                continue  # a file of before: derived from its static masks below
            if name not in state:
                raise RLearningError(f"resume state's replay buffer has no {name}")
            array = state[name].numpy()
            current = getattr(self, f"_{name}")
            if name in _STATIC_STORE:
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
        if "robot_free" not in state:
            self._derive_robot_free(np.arange(self.obs_capacity))
        self._index_static()
        self._n_obs, self._n_transitions, self._tail, self._current = (
            int(v) for v in state["counters"].tolist()
        )


def _static_key(obstacles: np.ndarray, free: np.ndarray, rate: np.ndarray | None) -> bytes:
    """The lookup key of a static part."""
    return obstacles.tobytes() + free.tobytes() + (b"" if rate is None else rate.tobytes())


def _doubled(rows: np.ndarray) -> np.ndarray:
    """``rows`` in a store of twice as many rows (at least 4), the new rows zero."""
    out = np.zeros((max(4, 2 * len(rows)), *rows.shape[1:]), dtype=rows.dtype)
    out[: len(rows)] = rows
    return out


_STATE_ARRAYS = ("dynamic", "static_id", "robot", "robot_free")
"""The arrays of the states (rows: observation slots)."""
_STATIC_STORE = ("static_obstacles", "static_free", "static_rate")
"""The arrays of the store of distinct static parts (rows: distinct maps, not states)."""
_TRANSITION_ARRAYS = ("obs_id", "next_id", "action", "reward", "detections", "duration")

_BUFFER_ARRAYS = (
    "dynamic",
    "static_id",
    "robot",
    "robot_free",
    "obs_id",
    "next_id",
    "action",
    "reward",
    "detections",
    "duration",
    "static_obstacles",
    "static_free",
)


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
        rate_maps: (K, B, H*W) float32 auxiliary targets of the states, or None.
    """

    obs: Tensor
    actions: Tensor
    rewards: Tensor
    detections: Tensor
    durations_s: Tensor
    next_obs: Tensor
    free: Tensor
    next_free: Tensor
    rate_maps: Tensor | None = None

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
                else None
                if getattr(arrays, f.name) is None
                else torch.from_numpy(getattr(arrays, f.name)).to(device)
                for f in fields(ReplayBatch)
            }
        )
