"""Baseline agents: ADT-greedy's rule by hand, the coverage cycle, random, and paired runs."""

import math

import numpy as np
import pytest

from csweep_mj.agents import AGENT_NAMES, make_agent
from csweep_mj.agents.adt_greedy import AdtGreedyAgent, AdtGreedyConfig, AdtGreedyTotalAgent
from csweep_mj.agents.coverage import CoverageAgent, boustrophedon_order
from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.events import EventSpec
from csweep_mj.core.grid_map import parse_grid_map
from csweep_mj.core.gridworld import GridWorld, make_gridworld
from csweep_mj.core.world import Agent

CORRIDOR = parse_grid_map("######\n#....#\n######\n", name="corridor")  # free cells 7, 8, 9, 10


def corridor_world():
    return GridWorld(CORRIDOR, EventSpec("periodic", 1, 0, n_locations=1))


def greedy_with_rates(rates):
    """ADT-greedy on the corridor with p_g = rates[g] (no prior), all cells seen at t = 0."""
    agent = AdtGreedyAgent(corridor_world(), config=AdtGreedyConfig(0.0, 1.0, 1000.0))
    for cell, p in rates.items():
        agent.unseen_s[cell] = 9.0
        agent.found_events[cell] = p * 10.0  # p = n / (T + 1)
    agent.reset(None, {})
    return agent


def test_adt_greedy_scores_a_hand_computed_case():
    agent = greedy_with_rates({7: 0.0, 8: 0.1, 9: 0.0, 10: 0.5})
    agent.now_s = 10.0
    # From cell 7 at t = 10 (every cell last seen at 0), paths enter cells 1 s apart:
    # wait at 7: 0; to 8: 0.1*11 / 1; to 9: (0.1*11 + 0*12) / 2; to 10: (1.1 + 0 + 0.5*13) / 3.
    assert agent.scores(7) == pytest.approx([0.0, 1.1, 0.55, 7.6 / 3])
    assert agent.act(None, {"time_s": 10.0, "robot_cell": 7}) == 10
    slower = greedy_with_rates({7: 0.0, 8: 0.1, 9: 0.0, 10: 0.1})
    assert slower.act(None, {"time_s": 10.0, "robot_cell": 7}) == 8  # (1.1 + 1.3) / 3 < 1.1


def test_adt_greedy_total_takes_the_trip_with_the_most_expected_events():
    """The literal reading of the paper's rule: no division by the trip's duration."""
    agent = greedy_with_rates({7: 0.0, 8: 0.1, 9: 0.0, 10: 0.1})
    total = AdtGreedyTotalAgent(corridor_world(), config=agent.config)
    total.found_events, total.unseen_s = agent.found_events, agent.unseen_s
    total.reset(None, {})
    total.now_s = 10.0
    assert total.scores(7) == pytest.approx([0.0, 1.1, 1.1, 2.4])
    assert total.act(None, {"time_s": 10.0, "robot_cell": 7}) == 10  # where per second goes to 8


def test_adt_greedy_update_follows_its_rule():
    agent = greedy_with_rates({8: 0.1, 10: 0.5})
    info = {
        "seen_cells": np.array([8, 9, 10]),
        "seen_times_s": np.array([11.0, 12.0, 13.0]),
        "detected_cells": np.array([10, 10]),
        "time_s": 13.0,
    }
    agent.observe(10, 0.0, None, info)
    fade = np.exp(-np.array([11.0, 12.0, 13.0]) / 1000.0)
    assert agent.found_events[[8, 9, 10]] == pytest.approx(fade * [1.0, 0.0, 5.0] + [0, 0, 2])
    assert agent.unseen_s[[8, 9, 10]] == pytest.approx(fade * [9.0, 0.0, 9.0] + [11, 12, 13])
    assert agent.last_seen_s[[8, 9, 10]].tolist() == [11.0, 12.0, 13.0]
    p = agent.rate_per_s[10]
    assert p == pytest.approx((fade[2] * 5 + 2) / (fade[2] * 9 + 13 + 1))


def test_adt_greedy_unlearns_towards_uniform_when_nothing_shows_up():
    agent = greedy_with_rates({8: 0.5})
    for k in range(1, 400):
        agent.observe(0, 0.0, None, {
            "seen_cells": np.array([7, 8, 9, 10]),
            "seen_times_s": np.full(4, 50.0 * k),
            "detected_cells": np.array([], dtype=np.int64),
            "time_s": 50.0 * k,
        })
    rates = agent.rate_per_s[[7, 8, 9, 10]]
    assert rates.max() - rates.min() < 1e-3 and rates[1] < 0.01


def test_boustrophedon_order_snakes_row_by_row():
    free = CORRIDOR.free_cells
    assert boustrophedon_order((3, 6), free).tolist() == [10, 9, 8, 7]  # row 1 runs right to left
    grid = parse_grid_map("...\n...\n", name="open")
    assert boustrophedon_order(grid.shape, grid.free_cells).tolist() == [0, 1, 2, 5, 4, 3]


def test_coverage_lap_sees_every_free_cell():
    world = make_gridworld("binomial", 1, 0)
    agent = CoverageAgent(world)
    obs, info = world.reset(seed=0)
    agent.reset(obs, info)
    seen = set(info["seen_cells"].tolist())
    decisions = 0
    while len(seen) < world.free_cells.size:
        action = agent.act(obs, info)
        obs, reward, _, _, info = world.step(action)
        agent.observe(action, reward, obs, info)
        seen.update(info["seen_cells"].tolist())
        decisions += 1
    assert decisions <= world.free_cells.size
    assert seen == set(world.free_cells.tolist())


def test_random_agent_picks_free_cells_only():
    world = make_gridworld("binomial", 1, 0)
    agent = make_agent("random", world, seed=1)
    _, info = world.reset(seed=0)
    picks = {agent.act(None, info) for _ in range(2000)}
    assert picks <= set(world.free_cells.tolist()) and len(picks) > 0.9 * world.free_cells.size


@pytest.mark.parametrize("name", AGENT_NAMES)
def test_every_agent_implements_the_interface(name):
    assert isinstance(make_agent(name, make_gridworld("binomial", 1, 0), seed=0), Agent)


def test_unknown_agent_and_stray_policy_are_refused():
    world = make_gridworld("binomial", 1, 0)
    with pytest.raises(ValueError, match="unknown agent"):
        make_agent("oracle", world, seed=0)
    with pytest.raises(ValueError, match="takes no --policy"):
        make_agent("random", world, seed=0, policy="x.pt")


@pytest.mark.parametrize("instance", [0, 1])
def test_coverage_detects_less_than_adt_greedy_on_binomial_bound_1(instance):
    def measure(name):
        world = make_gridworld("binomial", 1, instance)
        agent = make_agent(name, world, seed=0)
        return evaluate(world, agent, seed=0, steps_s=20000, warmup_s=2000)

    coverage, greedy = measure("coverage"), measure("adt-greedy")
    assert coverage.dps < greedy.dps
    assert coverage.adt > greedy.adt


@pytest.mark.parametrize("events", ["binomial", "periodic", "person"])
@pytest.mark.parametrize("name", AGENT_NAMES)
def test_dps_stays_under_the_upper_bound(events, name):
    world = make_gridworld(events, 1, 3)
    m = evaluate(world, make_agent(name, world, seed=2), seed=2, steps_s=5000, warmup_s=500)
    assert 0 <= m.dps <= m.dps_upper_bound
    assert m.sim_time_s == 5000 and m.decisions > 0
    assert m.adt is None or (math.isfinite(m.adt) and m.adt >= 0)
