"""The gridworld team as a PettingZoo AEC environment, checked by PettingZoo's own API test."""

import numpy as np
import pytest

pytest.importorskip("pettingzoo", reason="the pettingzoo extra is not installed")

from pettingzoo.test import api_test

from csweep_mj.core.gridworld import GridWorldSpec
from csweep_mj.core.team_aec import TeamSweepAEC


@pytest.mark.parametrize("team_channel", [False, True])
def test_the_team_passes_pettingzoos_api_test(team_channel):
    spec = GridWorldSpec(events="periodic", bound=1, robots=3, team_channel=team_channel)
    api_test(TeamSweepAEC(spec, max_time_s=300), num_cycles=200)


def test_agents_act_when_their_drive_ends_and_share_the_team_reward():
    env = TeamSweepAEC(GridWorldSpec(events="binomial", bound=1, robots=2), max_time_s=400)
    env.reset(seed=0)
    rng = np.random.default_rng(0)
    order = []
    for agent in env.agent_iter():
        obs, _, _, truncated, info = env.last()
        assert len(set(env.rewards.values())) == 1  # one team reward, every robot's
        if truncated:
            env.step(None)
            continue
        k = env.possible_agents.index(agent)
        assert obs[1].flat[env.world.robot_cells[k]] == 1.0 and obs[1].sum() == 1.0
        order.append(agent)
        env.step(int(rng.choice(np.flatnonzero(info["action_mask"]))))
    assert set(order) == {"robot_0", "robot_1"}
    assert order != ["robot_0", "robot_1"] * (len(order) // 2)  # turns follow the drives
    assert env.world.time_s == 400 and env.world.metrics.n_detected > 0
