"""Gymnasium's ids: make with every render mode, vector envs, int8 masks, fixed-size infos."""

import warnings

import gymnasium as gym
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

import csweep_mj  # noqa: F401 (registers the ids)

WRAPPED = "is different from the unwrapped version"
"""check_env's note that make's env is wrapped (make always wraps): the one warning allowed."""


def checked(env):
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        check_env(env, skip_render_check=False)
    assert [str(w.message) for w in caught if WRAPPED not in str(w.message)] == []


@pytest.mark.parametrize("render_mode", [None, "ansi", "rgb_array"])
def test_the_grid_id_passes_check_env_through_make_in_every_render_mode(render_mode):
    env = gym.make("csweep/Grid-v0", events="periodic", bound=1, instance=0,
                   render_mode=render_mode)
    checked(env)
    env.reset(seed=0)
    frame = env.render()
    if render_mode == "ansi":
        assert frame.count("R") == 1 and frame.count("\n") == 20
    elif render_mode == "rgb_array":
        assert frame.shape == (320, 320, 3) and frame.dtype == np.uint8
        robot = np.all(frame == (220, 20, 20), axis=2)
        assert robot.sum() == 16 * 16  # one cell, in the robot's colour
    else:
        assert frame is None


def test_the_house_id_passes_check_env_and_renders_the_scene_from_above():
    env = gym.make("csweep/House-v0", scene="empty_room_cubicle", render_mode="rgb_array",
                   render_size_px=96, time_limit_s=30)
    checked(env)
    env.reset(seed=0)
    frame = env.render()
    assert frame.shape == (96, 96, 3) and frame.dtype == np.uint8 and frame.std() > 0
    env.close()


def test_a_mask_from_the_info_samples_only_valid_goals():
    env = gym.make("csweep/Grid-v0", events="binomial", bound=1, instance=3)
    _, info = env.reset(seed=1)
    mask = info["action_mask"]
    assert mask.dtype == np.int8 and set(np.unique(mask)) == {0, 1}
    env.action_space.seed(0)
    goals = {int(env.action_space.sample(mask=mask)) for _ in range(200)}
    assert all(mask[g] == 1 for g in goals) and len(goals) > 50


@pytest.mark.parametrize("mode", ["sync", "async"])
def test_vector_envs_step_a_hundred_times(mode):
    envs = gym.make_vec("csweep/Grid-v0", num_envs=3, vectorization_mode=mode,
                        events="periodic", bound=1, instance=1)
    envs.action_space.seed(0)
    obs, info = envs.reset(seed=0)
    for _ in range(100):
        actions = [envs.single_action_space.sample(mask=m) for m in info["action_mask"]]
        obs, rewards, _, _, info = envs.step(np.array(actions))
    assert obs.shape == (3, 3, 20, 20) and rewards.shape == (3,)
    assert info["last_seen_s"].shape == (3, 400) and (info["time_s"] >= 100).all()
    envs.close()


def test_the_fixed_size_infos_hold_what_the_ragged_lists_say():
    fixed = gym.make("csweep/Grid-v0", events="periodic", bound=1, instance=0)
    ragged = gym.make("csweep/Grid-v0", events="periodic", bound=1, instance=0, ragged_info=True)
    _, f_info = fixed.reset(seed=4)
    _, r_info = ragged.reset(seed=4)
    last_seen = np.full(400, -np.inf)
    last_seen[r_info["seen_cells"]] = r_info["seen_times_s"]
    rng = np.random.default_rng(0)
    for _ in range(60):
        action = int(rng.choice(np.flatnonzero(f_info["action_mask"])))
        *_, f_info = fixed.step(action)
        *_, r_info = ragged.step(action)
        last_seen[r_info["seen_cells"]] = r_info["seen_times_s"]  # rebuilt from the lists
        np.testing.assert_array_equal(f_info["last_seen_s"], last_seen)
        detected = np.bincount(r_info["detected_cells"], minlength=400)
        np.testing.assert_array_equal(f_info["detected_per_cell"], detected)
        assert "seen_cells" not in f_info and f_info["time_s"] == r_info["time_s"]


def test_time_limit_s_truncates_at_that_simulated_second():
    env = gym.make("csweep/Grid-v0", events="periodic", bound=1, instance=0, time_limit_s=75)
    _, info = env.reset(seed=0)
    truncated, steps = False, 0
    while not truncated:
        goal = int(np.flatnonzero(info["action_mask"])[-1 if steps % 2 else 0])
        *_, truncated, info = env.step(goal)
        steps += 1
    assert info["time_s"] == 75 and steps > 1
    _, info = env.reset(seed=0, options={"time_limit_s": 10})  # a reset's option wins
    *_, truncated, info = env.step(int(np.flatnonzero(info["action_mask"])[-1]))
    assert truncated and info["time_s"] == 10


def test_bad_settings_are_refused_by_make():
    with pytest.raises(ValueError, match="render_mode"):
        gym.make("csweep/Grid-v0", render_mode="human")
    with pytest.raises(ValueError, match="time_limit_s"):
        gym.make("csweep/Grid-v0", time_limit_s=0)
