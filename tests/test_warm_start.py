"""A training that starts from a policy (``csweep_mj.agents.warm_start``): a team's network
starts out as the single-robot policy, its team channel at zero weight."""

import numpy as np
import pytest
import torch

from csweep_mj.agents.checkpoint import load_policy, network_from_dict
from csweep_mj.agents.errors import RLearningError
from csweep_mj.agents.qnet import ParamLayout
from csweep_mj.agents.unet import make_network
from csweep_mj.agents.warm_start import initial_state, widened_params
from csweep_mj.paths import POLICIES_DIR, SCENES_DIR
from csweep_mj.sim.costmap import CostmapConfig
from csweep_mj.sim.house_env import HouseConfig
from csweep_mj.sim.house_model import CubicleDraws, ModelConfig
from csweep_mj.sim.scene import load_scene
from csweep_mj.sim.team_house_model import TeamHouseModelWorld

POLICY = POLICIES_DIR / "house" / "house_dependent.pt"


def team_world(furniture_channel=True):
    house = HouseConfig(costmap=CostmapConfig(resolution_m=0.4), wait_action=False,
                        furniture_channel=furniture_channel)
    return TeamHouseModelWorld(load_scene(SCENES_DIR / "house_default.xml"), 2, house, 0,
                               ModelConfig(cubicle=CubicleDraws(randomize=False)),
                               team_channel=True)


def test_a_team_network_from_the_single_robot_policy_gives_the_policys_q_values():
    world = team_world()
    policy = load_policy(POLICY)
    net = make_network(world.grid_shape, 5, network_from_dict(policy.metadata.network))
    params, rho = initial_state(POLICY, net, world)
    assert rho == policy.metadata.rho
    with torch.no_grad():
        net.params.copy_(params[None])
    alone = policy.network()
    obs, _ = world.reset(seed=0)
    assert obs[4].sum() >= 1.0  # the other robot is in the team channel
    x = torch.as_tensor(obs)[None, None]
    with torch.no_grad():
        team_q, single_q = net(x), alone(x[:, :, :4])
    assert torch.allclose(team_q, single_q, atol=1e-5)
    assert not torch.equal(params[: alone.layout.size], policy.params)  # laid out anew


def test_widening_zero_pads_each_slot_and_refuses_a_smaller_or_other_layer():
    old = ParamLayout([("w", (2, 3), 3), ("b", (2,), 3)])
    new = ParamLayout([("w", (2, 4), 4), ("b", (2,), 4)])
    params = torch.arange(8, dtype=torch.float32)
    out = widened_params(params, old, new)
    assert out.tolist() == [0, 1, 2, 0, 3, 4, 5, 0, 6, 7]
    with pytest.raises(RLearningError, match="is"):
        widened_params(out, new, old)
    with pytest.raises(RLearningError, match="other layers"):
        widened_params(params, old, ParamLayout([("v", (2, 3), 3), ("b", (2,), 3)]))


def test_a_policy_for_other_channels_or_another_world_is_refused():
    world = team_world(furniture_channel=False)  # 4 channels: the count fits, the meaning not
    net = make_network(world.grid_shape, 4, network_from_dict(load_policy(POLICY).metadata.network))
    with pytest.raises(RLearningError, match="furniture_channel"):
        initial_state(POLICY, net, world)
    other = POLICIES_DIR / "house" / "empty_room_dependent.pt"
    with pytest.raises(RLearningError, match="init-policy"):
        initial_state(other, net, team_world())
    assert np.isfinite(load_policy(POLICY).metadata.rho)
