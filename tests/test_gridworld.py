"""The gridworld SMDP: Gymnasium contract, reward identity, detection, timing, determinism."""

import dataclasses
import json
import math

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env
from hypothesis import given, settings
from hypothesis import strategies as st

from csweep_mj.core.gridworld import GridWorld, GridWorldSpec, make_gridworld
from csweep_mj.core.world import (
    OBSTACLE_CHANNEL,
    ROBOT_CHANNEL,
    UNCERTAINTY_CHANNEL,
    telescoping_reward,
)

WORLDS = [
    ("binomial", 1, False),
    ("periodic", 3, False),
    ("binomial", None, False),
    ("person", 1, False),
    ("person", 1, True),
]


@pytest.mark.parametrize(("events", "bound", "person"), WORLDS)
def test_passes_gymnasium_check_env(events, bound, person):
    check_env(make_gridworld(events, bound, 0, person_channel=person), skip_render_check=True)


@pytest.mark.parametrize(("events", "bound", "person"), WORLDS)
def test_same_seed_gives_the_same_run_and_observations_are_valid(events, bound, person):
    def run(seed):
        world = make_gridworld(events, bound, 1, person_channel=person)
        obs, info = world.reset(seed=seed)
        rng = np.random.default_rng(0)
        trace = [obs]
        for _ in range(60):
            obs, reward, term, trunc, info = world.step(int(rng.choice(world.free_cells)))
            assert world.observation_space.contains(obs) and np.isfinite(obs).all()
            assert not term and not trunc
            trace.append(obs)
            trace.append(np.array([reward, info["detections"], info["duration_s"]]))
        return trace

    a, b, c = run(3), run(3), run(4)
    assert all(np.array_equal(x, y) for x, y in zip(a, b, strict=True))
    assert not all(np.array_equal(x, y) for x, y in zip(a, c, strict=True))


def test_observations_share_no_memory_between_steps_or_worlds():
    w1, w2 = make_gridworld("binomial", 1, 0), make_gridworld("binomial", 1, 0)
    o1, _ = w1.reset(seed=0)
    o2, _ = w2.reset(seed=0)
    o3, *_ = w1.step(int(w1.free_cells[0]))
    assert not np.shares_memory(o1, o2) and not np.shares_memory(o1, o3)


@given(st.lists(st.integers(0, 399), min_size=1, max_size=40), st.integers(0, 1000))
@settings(max_examples=40, deadline=None)
def test_rewards_telescope_to_n_phi_over_t(actions, seed):
    world = make_gridworld("periodic", 1, 2)
    world.reset(seed=seed)
    free = world.free_cells
    total = 0.0
    phi_1 = t_1 = None
    for n, a in enumerate(actions, start=1):
        _, reward, _, _, info = world.step(int(free[a % free.size]))
        total += reward
        if n == 1:
            phi_1, t_1 = info["detections_total"], info["time_s"]
            assert reward == 0.0
    n, phi_n, t_n = len(actions), info["detections_total"], info["time_s"]
    assert math.isclose(total, n * phi_n / t_n - phi_1 / t_1, rel_tol=1e-9, abs_tol=1e-9)


def test_telescoping_reward_formula():
    assert telescoping_reward(1, 3, 10.0, 0, 1.0) == 0.0
    assert telescoping_reward(3, 4, 20.0, 2, 10.0) == pytest.approx(3 * 4 / 20 - 2 * 2 / 10)


def test_robot_walks_a_shortest_path_at_one_cell_per_second():
    world = make_gridworld("binomial", 1, 0)
    obs, info = world.reset(seed=0, options={"start_cell": int(world.free_cells[0])})
    goal = int(world.free_cells[-1])
    distance = world.shortest_paths.distance(int(world.free_cells[0]), goal)
    obs, _, _, _, info = world.step(goal)
    assert info["duration_s"] == distance == info["time_s"]
    assert info["robot_cell"] == goal and obs[ROBOT_CHANNEL].flat[goal] == 1.0
    assert obs[ROBOT_CHANNEL].sum() == 1.0
    assert list(info["seen_cells"][-1:]) == [goal]
    assert np.array_equal(info["seen_times_s"], np.arange(1, distance + 1))


def test_choosing_its_own_cell_waits_one_second():
    world = make_gridworld("binomial", 1, 0)
    _, info = world.reset(seed=0)
    cell = info["robot_cell"]
    _, _, _, _, info = world.step(cell)
    assert info["duration_s"] == 1.0 and info["robot_cell"] == cell and not info["invalid_action"]


def test_a_wall_goal_is_invalid_and_waits():
    world = make_gridworld("binomial", 1, 0)
    _, info = world.reset(seed=0)
    assert not info["action_mask"][0]
    _, _, _, _, info2 = world.step(0)
    assert info2["invalid_action"] and info2["duration_s"] == 1.0
    assert info2["robot_cell"] == info["robot_cell"]
    with pytest.raises(ValueError, match="outside the grid"):
        world.step(400)


def test_uncertainty_channel_is_exp_of_time_since_seen():
    world = make_gridworld("binomial", 1, 0, alpha_per_s=0.1)
    start = int(world.free_cells[0])
    obs, _ = world.reset(seed=0, options={"start_cell": start})
    assert obs[UNCERTAINTY_CHANNEL].flat[start] == 1.0
    assert obs[UNCERTAINTY_CHANNEL].sum() == 1.0  # nothing else seen yet
    obs, _, _, _, info = world.step(int(world.free_cells[5]))
    t = info["time_s"]
    for cell, seen in zip(info["seen_cells"], info["seen_times_s"], strict=True):
        assert obs[UNCERTAINTY_CHANNEL].flat[cell] == pytest.approx(np.exp(-0.1 * (t - seen)))
    assert obs[UNCERTAINTY_CHANNEL].flat[start] == pytest.approx(np.exp(-0.1 * t))
    assert np.array_equal(obs[OBSTACLE_CHANNEL], world.grid_map.blocked.astype(np.float32))


def test_detections_are_reported_and_counted():
    world = make_gridworld("periodic", None, 0)
    world.reset(seed=0)
    total = 0
    for loc in world.locations * 20:
        _, _, _, _, info = world.step(loc.cell)
        total += info["detections"]
        assert info["detections"] == info["detected_cells"].size
        assert set(info["detected_cells"].tolist()) <= set(info["seen_cells"].tolist())
        assert info["detections_total"] == total == world.metrics.n_detected
    assert total > 0


def test_time_limit_cuts_the_last_step():
    world = make_gridworld("binomial", 1, 0)
    world.reset(seed=0, options={"start_cell": int(world.free_cells[0]), "time_limit_s": 5})
    _, _, _, truncated, info = world.step(int(world.free_cells[-1]))
    assert truncated and info["time_s"] == 5 and info["duration_s"] == 5


def test_person_channel_shows_the_person():
    world = make_gridworld("person", 1, 0, person_channel=True)
    obs, _ = world.reset(seed=0)
    assert obs.shape[0] == 4 and obs[3].sum() == 1.0
    assert obs[3].flat[world.events.person_cell] == 1.0
    with pytest.raises(ValueError, match="person"):
        make_gridworld("binomial", 1, 0, person_channel=True)


def test_ansi_render_shows_robot_and_walls():
    world = GridWorld(make_gridworld("person", 1, 0).grid_map,
                      make_gridworld("person", 1, 0).event_spec, render_mode="ansi")
    world.reset(seed=0)
    text = world.render()
    assert text.count("R") == 1 and text.splitlines()[0] == "#" * 20


def test_a_spec_makes_the_world_make_gridworld_makes_and_records_how():
    spec = GridWorldSpec(events="person", bound=2, instance=3, person_channel=True)
    world, same = spec.make(), make_gridworld("person", 2, 3, person_channel=True)
    assert world.locations == same.locations and world.event_spec == same.event_spec
    assert world.config == same.config and world.grid_map.sha256 == same.grid_map.sha256
    assert spec.make() is not world
    details = spec.details(world)
    later = ("adt_missed", "robots", "team_channel", "team_exclusion")  # left out at defaults
    assert details == {**{k: v for k, v in dataclasses.asdict(spec).items() if k not in later},
                       "map": world.grid_map.name}
    assert json.loads(json.dumps(details))["map"] == "house20.txt"
