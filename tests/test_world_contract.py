"""Contracts every world keeps, written once and run over the gridworld and every house scene."""

from pathlib import Path

import numpy as np
import pytest

from csweep_mj.core.gridworld import make_gridworld
from csweep_mj.sim.house_env import HouseWorld
from csweep_mj.sim.scene import load_scene, scene_files

OTHER_HOUSE = Path(__file__).parent / "data" / "other_house.xml"
GRID_WORLDS = {
    "grid-binomial-b1": lambda: make_gridworld("binomial", 1, 0),
    "grid-periodic-b6": lambda: make_gridworld("periodic", 6, 1),
    "grid-person-channel": lambda: make_gridworld("person", 1, 2, person_channel=True),
}
HOUSE_WORLDS = {
    path.stem: (lambda path=path: HouseWorld(load_scene(path)))
    for path in [*scene_files(), OTHER_HOUSE]
}
WORLDS = {**GRID_WORLDS, **HOUSE_WORLDS}
INFO_KEYS = {"action_mask", "robot_cell", "time_s", "duration_s", "detections",
             "detections_total", "seen_cells", "seen_times_s", "detected_cells", "invalid_action"}


def rollout(make, seed, n_decisions):
    """Observations and infos of a run whose goals are drawn from the action mask by ``seed``."""
    world = make()
    obs, info = world.reset(seed=seed)
    rng = np.random.default_rng(seed)
    trace = [(obs, info, 0.0)]
    for _ in range(n_decisions):
        goals = np.flatnonzero(info["action_mask"])
        obs, reward, terminated, truncated, info = world.step(int(rng.choice(goals)))
        assert not terminated and not truncated
        trace.append((obs, info, reward))
    return world, trace


@pytest.mark.parametrize("name", WORLDS)
def test_observations_are_finite_in_their_space_and_infos_complete(name):
    n = 3 if name in HOUSE_WORLDS else 30
    world, trace = rollout(WORLDS[name], seed=1, n_decisions=n)
    for obs, info, reward in trace:
        assert world.observation_space.contains(obs) and np.isfinite(obs).all()
        assert obs[1].sum() == 1.0 and obs[1].ravel()[info["robot_cell"]] == 1.0
        assert info.keys() >= INFO_KEYS and np.isfinite(reward)
        assert info["action_mask"].shape == (world.action_space.n,)
        assert info["detections"] == info["detected_cells"].size
    times = [info["time_s"] for _, info, _ in trace]
    durations = [info["duration_s"] for _, info, _ in trace[1:]]
    assert np.allclose(np.diff(times), durations) and min(durations) > 0


@pytest.mark.parametrize("name", WORLDS)
def test_same_seed_same_run(name):
    n = 2 if name in HOUSE_WORLDS else 20
    _, a = rollout(WORLDS[name], seed=4, n_decisions=n)
    _, b = rollout(WORLDS[name], seed=4, n_decisions=n)
    for (obs_a, info_a, r_a), (obs_b, info_b, r_b) in zip(a, b, strict=True):
        assert np.array_equal(obs_a, obs_b) and r_a == r_b
        assert info_a["time_s"] == info_b["time_s"]
        assert np.array_equal(info_a["seen_cells"], info_b["seen_cells"])


@pytest.mark.parametrize("name", WORLDS)
def test_no_memory_is_shared_between_steps(name):
    _, trace = rollout(WORLDS[name], seed=2, n_decisions=2)
    (o0, i0, _), (o1, i1, _), _ = trace
    assert not np.shares_memory(o0, o1)
    assert not np.shares_memory(i0["action_mask"], i1["action_mask"])
