"""Robot teams in the gridworld: one robot per cell, events counted once, team strategies."""

import json
import subprocess
import sys

import numpy as np
import pytest

from csweep_mj.agents import make_agent
from csweep_mj.agents.checkpoint import CheckpointMismatchError, load_policy
from csweep_mj.agents.trainer import RLearningConfig, train
from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.events import EventSpec
from csweep_mj.core.grid_map import parse_grid_map
from csweep_mj.core.gridworld import GridWorldSpec
from csweep_mj.core.team_gridworld import TeamError, TeamGridWorld


class CheckedTeam(TeamGridWorld):
    """A team world that checks, after every simulated second, that no two robots share a cell
    and that every robot stands on a free cell."""

    seconds_checked = 0

    def _advance_second(self, seen, detected):
        super()._advance_second(seen, detected)
        cells = self._cells
        assert len(set(cells)) == len(cells), f"robots share a cell at {self._t} s: {cells}"
        assert all(self._mask[c] for c in cells)
        self.seconds_checked += 1


def team(events="periodic", robots=3, instance=0, grid_map=None, team_exclusion=False):
    spec = GridWorldSpec(events=events, bound=1, instance=instance)
    base = spec.make()
    return CheckedTeam(grid_map or base.grid_map, base.event_spec, robots,
                       team_exclusion=team_exclusion)


@pytest.mark.parametrize("agent", ["adt-greedy", "adt-greedy-total", "coverage"])
@pytest.mark.parametrize("robots", [2, 4])
def test_no_two_robots_ever_share_a_cell_and_each_event_counts_once(agent, robots):
    world = team(robots=robots)
    measure = evaluate(world, make_agent(agent, world, seed=0), seed=3, steps_s=3000)
    assert world.seconds_checked == 3000
    assert sum(world.robot_detections) == world.metrics.n_detected == round(measure.dps * 3000)
    assert world.metrics.n_detected <= world.metrics.n_occurred
    assert sum(world.robot_decisions) > robots


def test_two_robots_head_on_in_a_corridor_give_way_and_keep_driving():
    corridor = parse_grid_map("#########\n#.......#\n#########\n", name="corridor")
    spec = EventSpec(kind="periodic", bound=1, instance=0, n_locations=2)
    world = CheckedTeam(corridor, spec, 2)
    ends = [int(corridor.free_cells[0]), int(corridor.free_cells[-1])]
    _, info = world.reset(seed=0, options={"start_cells": ends})
    arrived = 0
    while world.time_s < 300:  # each robot keeps driving to the other end
        robot = info["robot"]
        goal = ends[1] if info["robot_cells"][robot] == ends[0] else ends[0]
        *_, info = world.step(goal)
        arrived += int(info["robot_cells"][info["robot"]] in ends)
    assert world.seconds_checked >= 300 and arrived > 5
    assert sum(world.robot_distance_cells) > 300


def test_team_adt_greedy_never_picks_another_robots_cell_or_goal():
    world = team(robots=4)
    agent = make_agent("adt-greedy", world, seed=0)
    obs, info = world.reset(seed=1)
    agent.reset(obs, info)
    for _ in range(300):
        action = agent.act(obs, info)
        others = [j for j in range(4) if j != info["robot"]]
        assert action not in info["robot_cells"][others]
        assert action not in info["robot_goals"][others]
        obs, reward, _, _, info = world.step(action)
        agent.observe(action, reward, obs, info)


def test_team_exclusion_leaves_the_other_robots_cells_and_goals_out_of_the_valid_goals():
    world = team(robots=4, team_exclusion=True)
    rng = np.random.default_rng(0)
    _, info = world.reset(seed=2)
    excluded = invalid = 0
    for _ in range(400):
        robot, mask = info["robot"], info["action_mask"]
        others = [j for j in range(4) if j != robot]
        taken = {*info["robot_cells"][others].tolist(), *info["robot_goals"][others].tolist()}
        assert mask[info["robot_cells"][robot]]
        expected = world.free_cells[~np.isin(world.free_cells, list(taken - {-1}))]
        expected = np.union1d(expected, [info["robot_cells"][robot]])
        assert np.array_equal(np.flatnonzero(mask), expected)
        excluded += int(world._mask.sum() - mask.sum())
        goal = int(rng.choice(np.flatnonzero(mask))) if rng.random() < 0.8 else int(
            rng.choice(list(taken - {-1})))
        *_, info = world.step(goal)
        assert info["invalid_action"] == (not mask[goal])
        invalid += int(info["invalid_action"])
    assert excluded > 0 and invalid > 0


def test_without_team_exclusion_every_free_cell_stays_a_valid_goal():
    world = team(robots=4)
    _, info = world.reset(seed=2)
    for _ in range(50):
        assert np.array_equal(info["action_mask"], world._mask)
        *_, info = world.step(int(world.free_cells[info["robot"]]))


def test_team_coverage_splits_the_patrol_into_parts_of_equal_length():
    world = team(robots=3)
    agent = make_agent("coverage", world, seed=0)
    sizes = [part.size for part in agent._parts]
    assert max(sizes) - min(sizes) <= 1 and sum(sizes) == world.free_cells.size
    assert set(np.concatenate(agent._parts).tolist()) == set(world.free_cells.tolist())


def test_a_second_adt_greedy_robot_adds_detections():
    dps = []
    for robots in (1, 2):
        world = GridWorldSpec(events="binomial", bound=1, instance=1, robots=robots).make()
        dps.append(evaluate(world, make_agent("adt-greedy", world, seed=0), seed=0,
                            steps_s=4000).dps)
    assert dps[1] > 1.3 * dps[0]


def run_cli(*args):
    return subprocess.run([sys.executable, "-m", "csweep_mj.cli", "grid", "eval", "--agent",
                           "adt-greedy", "--events", "periodic", "--bound", "1", "--instance",
                           "0", "--steps", "500", "--json", *args],
                          capture_output=True, text=True, check=False)


def test_one_robot_gives_the_same_bytes_as_before_teams():
    assert run_cli("--robots", "1").stdout == run_cli().stdout
    record = GridWorldSpec(events="periodic", bound=1).as_record()
    assert {"robots", "team_channel", "team_exclusion", "adt_missed"}.isdisjoint(record)


def test_a_team_eval_reports_each_robots_share():
    done = run_cli("--robots", "3")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["robots"] == 3 and len(result["per_robot"]) == 3
    assert sum(r["detections"] for r in result["per_robot"]) == result["detections"]


@pytest.mark.parametrize("args, fragment", [
    (["--robots", "0"], "positive integer"),
    (["--robots", "400"], "do not fit"),
    (["--robots", "2", "--start-cells", "21,21"], "given twice"),
    (["--robots", "2", "--start-cells", "21"], "1 cells for 2 robots"),
    (["--robots", "2", "--start-cells", "0,21"], "not a free cell"),
    (["--team-exclusion"], "--team-exclusion needs a team"),
    (["--team-channel"], "--team-channel needs a team"),
])
def test_hostile_team_flags_give_one_line_and_exit_2(args, fragment):
    done = run_cli(*args)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert fragment in done.stderr


def test_a_team_trains_one_shared_network_that_each_robot_uses_from_its_own_seat(tmp_path):
    tiny = tmp_path / "tiny.txt"
    tiny.write_text("########\n" + "#......#\n" * 6 + "########\n")
    world_spec = GridWorldSpec(events="periodic", bound=1, instance=1, map_path=str(tiny),
                               n_locations=1, period_range_s=(10, 10), robots=2,
                               team_channel=True)
    config = RLearningConfig(world=world_spec, buffer_size=5_000, learning_starts=200,
                             eval_interval_steps=250, eval_duration_s=500.0, max_steps=750,
                             epsilon_decay_steps=750, learning_rate=1e-3, target_sync_steps=100,
                             rho_rule="observed", threads=1)
    result = train(config, tmp_path / "team.pt")
    policy = load_policy(result.policy_path)
    assert policy.metadata.world_details["robots"] == 2
    assert policy.metadata.world_details["team_channel"] is True
    base = world_spec.make()
    world = CheckedTeam(base.grid_map, base.event_spec, 2, team_channel=True)
    agent = make_agent("dps-max", world, seed=0, policy=result.policy_path)
    dps = [evaluate(world, agent, seed=100 + i, steps_s=600).dps for i in range(3)]
    assert min(dps) >= 0.08  # one event every 10 s: 0.1 with a robot waiting on its cell
    assert world.seconds_checked == 3 * 600
    without = GridWorldSpec(events="periodic", bound=1, instance=1, map_path=str(tiny),
                            n_locations=1, period_range_s=(10, 10), robots=2).make()
    with pytest.raises(CheckpointMismatchError, match="3 observation channels, trained with 4"):
        make_agent("dps-max", without, seed=0, policy=result.policy_path)


@pytest.mark.parametrize("args, fragment", [
    (["grid", "train", "--robots", "400"], "do not fit"),
    (["grid", "eval", "--agent", "dps-max", "--policy", "grid/periodic_b1_i0", "--robots", "2",
      "--team-channel", "--steps", "100"], "4 observation channels, trained with 3"),
])
def test_a_team_policy_that_cannot_be_trained_or_does_not_fit_is_one_line(args, fragment,
                                                                          tmp_path):
    done = subprocess.run([sys.executable, "-m", "csweep_mj.cli", *args, "--events", "periodic",
                           "--bound", "1", "--instance", "0",
                           *(["--out", str(tmp_path / "t.pt")] if "train" in args else [])],
                          capture_output=True, text=True, check=False)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert fragment in done.stderr and not (tmp_path / "t.pt").exists()


def test_a_team_agent_needs_a_team_version_and_a_team_two_robots():
    world = GridWorldSpec(events="periodic", bound=1, robots=2).make()
    with pytest.raises(ValueError, match="no team version"):
        make_agent("random", world, seed=0)
    with pytest.raises(TeamError, match="at least 2"):
        TeamGridWorld(world.grid_map, world.event_spec, 1)
    with pytest.raises(TeamError, match="binomial or periodic"):
        GridWorldSpec(events="person", bound=1, robots=2).make()


def test_the_partition_rule_keeps_every_robot_in_its_region_and_balances_the_workloads():
    world = team(events="binomial", robots=3, instance=2)
    agent = make_agent("adt-partition", world, seed=0)
    obs, info = world.reset(seed=0)
    agent.reset(obs, info)
    free = world.free_cells
    assert set(agent.region[free]) == {0, 1, 2} and (agent.region[free] >= 0).all()
    for _ in range(600):
        action = agent.act(obs, info)
        assert agent.region[action] == info["robot"] or action == info["robot_cells"][
            info["robot"]]
        obs, reward, _, _, info = world.step(action)
        agent.observe(action, reward, obs, info)
    load = agent.workloads()
    assert np.ptp(load) < 0.25 * load.mean()  # renegotiated to within a quarter of the mean
    assert agent.rebalance(info["robot_cells"]) <= agent.max_trades
