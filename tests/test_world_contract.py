"""Contracts every world keeps, run over the gridworld, every house scene and a third world
built on ``SweepEnv`` alone."""

import math
from pathlib import Path

import numpy as np
import pytest
from gymnasium import spaces

from csweep_mj.agents.adt_greedy import AdtGreedyAgent
from csweep_mj.agents.random_agent import RandomAgent
from csweep_mj.core.evaluation import RunTrace, evaluate
from csweep_mj.core.gridworld import make_gridworld
from csweep_mj.core.metrics import adt, dps
from csweep_mj.core.sweep_env import SweepEnv, uncertainty_channel
from csweep_mj.core.world import UNCERTAINTY_CHANNEL
from csweep_mj.sim.house_agents import make_house_agent
from csweep_mj.sim.house_env import HouseWorld, mark_seen, sight_disk
from csweep_mj.sim.scene import SCENES_DIR, load_scene, scene_files


class Corridor(SweepEnv):
    """A third world on ``SweepEnv`` alone: a 1 x 8 corridor walked one cell a second, each
    sighting seeing the robot's cell and its two neighbours, no events."""

    grid_shape = (1, 8)
    alpha_per_s = 0.1

    def __init__(self):
        self.observation_space = spaces.Box(0.0, 1.0, (3, 1, 8), np.float32)
        self.action_space = spaces.Discrete(8)
        self._mask = np.ones(8, dtype=bool)
        self._set_obstacles(np.zeros((1, 8)))

    @property
    def time_s(self):
        return float(self._t)

    @property
    def robot_cell(self):
        return self._cell

    def reset(self, *, seed=None, options=None):
        super().reset(seed=seed)
        self._reset_sweep((options or {}).get("time_limit_s", np.inf))
        self._t, self._cell = 0, int(self.np_random.integers(8))
        info = self._sense([self._cell], [0.0], -1.0)
        return self._observation(), info

    def step(self, action):
        goal, t0 = self._goal_of(action), self._t
        way = 1 if goal >= self._cell else -1
        path = list(range(self._cell + way, goal + way, way)) or [self._cell]
        path = path[: max(int(min(self.time_limit_s - t0, len(path))), 0)]
        self._cell = path[-1] if path else self._cell
        self._t = t0 + len(path)
        info = self._sense(path, [float(t0 + 1 + k) for k in range(len(path))], t0)
        return self._observation(), self._end_decision(0), False, self._truncated(), info

    def _sense(self, cells, times_s, since_s):
        for cell, t_s in zip(cells, times_s, strict=True):
            mark_corridor(self._last_seen, cell, t_s)
        seen = np.flatnonzero(self._last_seen.ravel() > since_s)
        return self._sweep_info(
            duration_s=self._t - max(since_s, 0), seen_cells=seen,
            seen_times_s=self._last_seen.ravel()[seen], sight_cells=cells, sight_times_s=times_s,
            detected=[], invalid=False,
        )


def mark_corridor(last_seen, cell, t_s):
    last_seen[0, max(cell - 1, 0) : cell + 2] = t_s


def mark_cell(last_seen, cell, t_s):
    last_seen.flat[cell] = t_s


def sight_marker(world):
    """How ``world`` marks one sighting in a grid of last-seen times."""
    if isinstance(world, HouseWorld):
        disk = sight_disk(world.config.detection_radius_m / world.config.costmap.resolution_m)
        return lambda last_seen, cell, t_s: mark_seen(last_seen, cell, t_s, disk)
    return mark_corridor if isinstance(world, Corridor) else mark_cell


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
WORLDS = {**GRID_WORLDS, **HOUSE_WORLDS, "corridor": Corridor}
INFO_KEYS = {"action_mask", "robot_cell", "time_s", "duration_s", "detections",
             "detections_total", "seen_cells", "seen_times_s", "sight_cells", "sight_times_s",
             "detected_cells", "invalid_action"}
CONTRACT_WORLDS = {
    "grid-periodic-b1": lambda: make_gridworld("periodic", 1, 0),
    "grid-person-channel": GRID_WORLDS["grid-person-channel"],
    "house_default": HOUSE_WORLDS["house_default"],
    "empty_room_cubicle": HOUSE_WORLDS["empty_room_cubicle"],
    "corridor": Corridor,
}
"""The worlds of the contract's finer tests: the gridworld, two house scenes, a third world."""


def n_decisions(name):
    return 6 if name in HOUSE_WORLDS else 40


def rollout(make, seed, n_decisions, time_limit_s=None):
    """The reset and the steps of a run whose goals are drawn from the action mask by ``seed``,
    as (obs, info, reward), until ``n_decisions`` or the time limit (when one is given)."""
    world = make()
    options = None if time_limit_s is None else {"time_limit_s": time_limit_s}
    obs, info = world.reset(seed=seed, options=options)
    rng = np.random.default_rng(seed)
    trace = [(obs, info, 0.0)]
    for _ in range(n_decisions):
        goals = np.flatnonzero(info["action_mask"])
        obs, reward, terminated, truncated, info = world.step(int(rng.choice(goals)))
        assert not terminated and (time_limit_s is not None or not truncated)
        trace.append((obs, info, reward))
        if truncated:
            break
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


@pytest.mark.parametrize("name", CONTRACT_WORLDS)
def test_sightings_come_once_a_second_in_order_and_are_seen(name):
    _, trace = rollout(CONTRACT_WORLDS[name], seed=3, n_decisions=n_decisions(name))
    _, reset_info, _ = trace[0]
    assert reset_info["sight_cells"].tolist() == [reset_info["robot_cell"]]
    assert reset_info["sight_times_s"].tolist() == [0.0]
    t0_s = 0.0
    for _, info, _ in trace:
        cells, times = info["sight_cells"], info["sight_times_s"]
        assert cells.dtype == np.int64 and times.dtype == np.float64
        assert cells.shape == times.shape == (times.size,)
        if info["duration_s"] > 0:  # a step (not the reset): one sighting per second crossed
            whole_s = np.arange(np.floor(t0_s) + 1, np.floor(info["time_s"]) + 1)
            assert np.array_equal(times, whole_s)
        seen_at = dict(zip(info["seen_cells"].tolist(), info["seen_times_s"].tolist(),
                           strict=True))
        assert all(seen_at[c] >= t for c, t in zip(cells.tolist(), times.tolist(), strict=True))
        t0_s = info["time_s"]


@pytest.mark.parametrize("name", CONTRACT_WORLDS)
def test_uncertainty_channel_rebuilds_from_the_sightings_alone(name):
    world, trace = rollout(CONTRACT_WORLDS[name], seed=5, n_decisions=n_decisions(name))
    mark = sight_marker(world)
    last_seen = np.full(world.grid_shape, -np.inf)
    for obs, info, _ in trace:
        for cell, t_s in zip(info["sight_cells"].tolist(), info["sight_times_s"].tolist(),
                             strict=True):
            mark(last_seen, cell, t_s)
        rebuilt = uncertainty_channel(last_seen, info["time_s"], world.alpha_per_s)
        assert np.array_equal(rebuilt, obs[UNCERTAINTY_CHANNEL])


@pytest.mark.parametrize("name", CONTRACT_WORLDS)
def test_rewards_telescope_to_the_detection_rate(name):
    _, trace = rollout(CONTRACT_WORLDS[name], seed=6, n_decisions=n_decisions(name))
    steps = [(info["detections_total"], info["time_s"], reward) for _, info, reward in trace[1:]]
    n = len(steps)
    (phi_1, t_1, r_1), (phi_n, t_n, _) = steps[0], steps[-1]
    assert r_1 == 0.0
    assert sum(r for _, _, r in steps) == pytest.approx(n * phi_n / t_n - phi_1 / t_1, abs=1e-12)
    for k in range(1, n):  # each reward from the infos alone
        (phi_prev, t_prev, _), (phi, t, r) = steps[k - 1], steps[k]
        assert r == pytest.approx((k + 1) * phi / t - k * phi_prev / t_prev, abs=1e-12)


@pytest.mark.parametrize("name", CONTRACT_WORLDS)
def test_a_time_limit_cuts_the_last_step_short_and_truncates_there(name):
    limit_s = 25.0 if name in HOUSE_WORLDS else 30.0
    world, trace = rollout(CONTRACT_WORLDS[name], seed=7, n_decisions=200, time_limit_s=limit_s)
    _, info, _ = trace[-1]
    assert info["time_s"] == pytest.approx(limit_s) and world.time_s == pytest.approx(limit_s)
    assert info["sight_times_s"].size == 0 or info["sight_times_s"].max() <= limit_s
    world.set_time_limit(limit_s + 2)
    goals = np.flatnonzero(info["action_mask"])
    *_, truncated, info = world.step(int(goals[0]))
    assert info["time_s"] <= limit_s + 2 + 1e-9 and truncated == (info["time_s"] >= limit_s + 2)


def test_a_world_without_its_own_pieces_cannot_be_built():
    class Partial(SweepEnv):
        grid_shape = (1, 1)

    with pytest.raises(TypeError, match="abstract"):
        Partial()


def test_the_gridworld_senses_each_cell_it_enters_at_the_second_it_enters_it():
    world = make_gridworld("periodic", 1, 0)
    _, info = world.reset(seed=0)
    start, goal = info["robot_cell"], int(world.free_cells[-1])
    *_, info = world.step(goal)
    path = world.shortest_paths.path(start, goal)
    assert np.array_equal(info["sight_cells"], path) and info["sight_cells"][-1] == goal
    assert np.array_equal(info["sight_times_s"], np.arange(1.0, path.size + 1))
    assert np.array_equal(info["seen_cells"], info["sight_cells"])


def test_the_house_senses_a_disc_around_each_sighting():
    world = HouseWorld(load_scene(SCENES_DIR / "empty_room_cubicle.xml"))
    _, info = world.reset(seed=0)
    (cell,) = info["sight_cells"].tolist()
    width = world.grid_shape[1]
    rows, cols = np.divmod(info["seen_cells"], width)
    row, col = divmod(cell, width)
    radius_cells = world.config.detection_radius_m / world.costmap.resolution_m
    d2 = (rows - row) ** 2 + (cols - col) ** 2
    assert d2.max() <= radius_cells**2 and info["seen_cells"].size == sight_disk(radius_cells).sum()


EVENT_WORLDS = {name: make for name, make in CONTRACT_WORLDS.items() if name != "corridor"}
"""The contract's worlds that have events and the agents' full interface."""


def recompute_from_trace(trace):
    """ADT and DPS by the paper's formulas from a run's trace alone (``core.metrics.adt``)."""
    closed = [
        e.detected_s if e.detected_s is not None else e.vanished_s for e in trace.events
    ]
    start_s = trace.start_s if trace.start_s > 0 else None
    measured_adt = adt([e.occurred_s for e in trace.events], closed, trace.end_s, start_s)
    detections = sum(
        e.detected_s is not None and (start_s is None or e.detected_s > start_s)
        for e in trace.events
    )
    return measured_adt, dps(detections, trace.end_s - trace.start_s)


@pytest.mark.parametrize("name", EVENT_WORLDS)
@pytest.mark.parametrize("warmup_s", [0, 37])
def test_adt_and_dps_recomputed_from_the_trace_equal_the_measure(name, warmup_s):
    world = EVENT_WORLDS[name]()
    trace = RunTrace()
    steps_s = 60 if name in HOUSE_WORLDS else 400
    agent = (
        make_house_agent("random", world, seed=3)
        if name in HOUSE_WORLDS
        else RandomAgent(world, seed=3)
    )
    measure = evaluate(world, agent, seed=3, steps_s=steps_s, warmup_s=warmup_s, trace=trace)
    measured_adt, measured_dps = recompute_from_trace(trace)
    assert trace.end_s == warmup_s + steps_s and trace.start_s == warmup_s and trace.events
    assert math.isclose(measured_dps, measure.dps)
    if measure.adt is None:
        assert math.isnan(measured_adt)
    else:
        assert math.isclose(measured_adt, measure.adt)
    assert sum(d.detections for d in trace.decisions) == sum(
        e.detected_s is not None for e in trace.events
    )


@pytest.mark.parametrize("name", EVENT_WORLDS)
def test_a_warmup_does_not_change_any_decision(name):
    """The same run with and without a warm-up: only the counting differs."""
    runs = []
    for warmup_s, steps_s in ((0, 90), (50, 40)):
        world = EVENT_WORLDS[name]()
        trace = RunTrace()
        agent = (
            make_house_agent("adt-greedy", world, seed=0)
            if name in HOUSE_WORLDS
            else AdtGreedyAgent(world)
        )
        evaluate(world, agent, seed=5, steps_s=steps_s, warmup_s=warmup_s, trace=trace)
        runs.append(trace)
    assert runs[0].decisions == runs[1].decisions and len(runs[0].decisions) > 1
    assert runs[0].events == runs[1].events
