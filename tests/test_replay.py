"""The replay buffer's branches, rate maps and store of distinct maps."""

import numpy as np
import pytest
import torch

from csweep_mj.agents.errors import RLearningError
from csweep_mj.agents.replay import ReplayBuffer

SHAPE = (4, 5)
CELLS = SHAPE[0] * SHAPE[1]


def state(robot: int, obstacles: np.ndarray | None = None, value: float = 0.5) -> np.ndarray:
    obs = np.zeros((3, *SHAPE), dtype=np.float32)
    if obstacles is not None:
        obs[0] = obstacles.reshape(SHAPE)
    obs[1].flat[robot] = 1.0
    obs[2] = value
    return obs


FREE = np.ones(CELLS, dtype=bool)


def test_a_branch_is_a_transition_from_the_current_state_which_stays() -> None:
    buffer = ReplayBuffer(10, SHAPE, 3)
    buffer.begin(state(0), FREE)
    buffer.add_branch(7, 0.5, 1.0, 3.0, state(7, value=0.25), FREE)
    buffer.add(2, 0.0, 0.0, 1.0, state(2), FREE)
    batch = buffer.sample(np.random.default_rng(0), 40)
    branch = batch.actions == 7
    assert branch.any() and (batch.actions == 2).any()
    # Both leave the first state; each reaches its own.
    assert np.all(batch.obs[:, 1].reshape(40, -1)[:, 0] == 1.0)
    assert np.all(batch.next_obs[branch, 1].reshape(-1, CELLS)[:, 7] == 1.0)
    assert np.all(batch.next_obs[branch, 2] == 0.25)
    assert np.all(batch.durations_s[branch] == 3.0) and np.all(batch.detections[branch] == 1.0)


def test_thousands_of_distinct_maps_are_stored_without_a_copy_per_map() -> None:
    buffer = ReplayBuffer(3000, SHAPE, 3, obs_capacity=3100)
    # 2,000 distinct maps: the bits of 0..1999 spread over the grid's cells.
    bits = (np.arange(2000)[:, None] >> np.arange(CELLS)[None, :]) & 1
    maps = np.random.default_rng(1).permutation(bits.astype(np.float32), axis=1)
    buffer.begin(state(0, maps[0]), FREE)
    stores = {id(buffer._static_obstacles)}
    for m in maps[1:]:
        buffer.add(0, 0.0, 0.0, 1.0, state(0, m), FREE)
        stores.add(id(buffer._static_obstacles))
    assert len(stores) <= 12  # the store doubles: log2(2000) + 1 copies, not 2000
    batch = buffer.sample(np.random.default_rng(2), 64)
    for obs in batch.obs:
        assert any(np.array_equal(obs[0].ravel(), m) for m in maps)
    # A resume file holds the maps themselves, not the store's spare rows.
    saved = buffer.state_dict()
    assert saved["static_obstacles"].shape == (2000, CELLS)
    restored = ReplayBuffer(3000, SHAPE, 3, obs_capacity=3100)
    restored.load_state_dict(saved)
    again = restored.sample(np.random.default_rng(2), 64)
    assert np.array_equal(again.obs, batch.obs)


def test_rate_maps_follow_their_states_and_round_trip() -> None:
    buffer = ReplayBuffer(20, SHAPE, 3, rate_maps=True)
    walls = np.zeros(CELLS, dtype=np.float32)
    walls[3] = 1.0
    rates = [np.full(CELLS, 0.1, np.float32), np.full(CELLS, 0.7, np.float32)]
    buffer.begin(state(0), FREE, rates[0])
    buffer.add(1, 0.0, 0.0, 1.0, state(1, walls), FREE, rates[1])
    buffer.add(2, 0.0, 0.0, 1.0, state(2, walls), FREE, rates[1])
    batch = buffer.sample(np.random.default_rng(0), 30)
    first = batch.actions == 1  # from the state without walls
    assert np.all(batch.rate_maps[first] == np.float32(0.1))
    assert np.all(batch.rate_maps[~first] == np.float32(0.7))
    restored = ReplayBuffer(20, SHAPE, 3, rate_maps=True)
    restored.load_state_dict(buffer.state_dict())
    assert np.array_equal(restored.sample(np.random.default_rng(0), 30).rate_maps, batch.rate_maps)
    plain = ReplayBuffer(20, SHAPE, 3)
    with pytest.raises(RLearningError, match="no static_rate"):
        restored.load_state_dict(plain.state_dict())


def test_a_buffer_with_rate_maps_takes_one_with_every_state_and_others_none() -> None:
    with pytest.raises(RLearningError, match="rate maps"):
        ReplayBuffer(5, SHAPE, 3, rate_maps=True).begin(state(0), FREE)
    with pytest.raises(RLearningError, match="rate maps"):
        ReplayBuffer(5, SHAPE, 3).begin(state(0), FREE, np.zeros(CELLS))


def test_masks_without_the_robots_own_cell_share_one_static_part_and_round_trip() -> None:
    buffer = ReplayBuffer(20, SHAPE, 3)
    masks = []
    for robot in range(6):
        mask = FREE.copy()
        mask[robot] = False  # a world without the wait action
        masks.append(mask)
    buffer.begin(state(0), masks[0])
    for robot in range(1, 6):
        buffer.add(robot, 0.0, 0.0, 1.0, state(robot), masks[robot])
    assert len(buffer._static_keys) == 1
    batch = buffer.sample(np.random.default_rng(0), 40)
    for obs, free, next_obs, next_free in zip(
        batch.obs, batch.free, batch.next_obs, batch.next_free, strict=True
    ):
        assert np.array_equal(free, masks[int(np.argmax(obs[1]))])
        assert np.array_equal(next_free, masks[int(np.argmax(next_obs[1]))])
    # A resume state of before the robot cell's own flag derives it from its static masks.
    plain = ReplayBuffer(20, SHAPE, 3)
    plain.begin(state(0), masks[0])
    plain.add(1, 0.0, 0.0, 1.0, state(1), FREE)
    saved = plain.state_dict()
    # As the old store held them: each state's own mask, one static part per mask.
    saved["static_free"] = torch.from_numpy(np.stack([masks[0], FREE]))
    saved["static_obstacles"] = torch.zeros((2, CELLS))
    saved["static_id"][1] = 1
    del saved["robot_free"]
    restored = ReplayBuffer(20, SHAPE, 3)
    restored.load_state_dict(saved)
    batch = restored.sample(np.random.default_rng(1), 10)
    assert np.array_equal(batch.free[0], masks[0]) and np.array_equal(batch.next_free[0], FREE)
