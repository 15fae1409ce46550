"""The U-Net Q-network (``csweep_mj.agents.unet``), beyond the paper."""

import pytest
import torch

from csweep_mj.agents.checkpoint import (
    CheckpointError,
    Policy,
    PolicyMetadata,
    WorldIdentity,
    load_policy,
    network_from_dict,
    network_to_dict,
    save_policy,
)
from csweep_mj.agents.qnet import DoubleQTargets, QNet, QNetError
from csweep_mj.agents.unet import (
    UNET_PRESETS,
    AuxiliaryTargets,
    UNetConfig,
    UNetQNet,
    make_network,
)

GRID = (20, 19)  # neither side a multiple of the network's 16-cell stride
AUX = UNetConfig(aux_head=True)


def states(n: int, seed: int = 0, groups: int = 1) -> torch.Tensor:
    generator = torch.Generator().manual_seed(seed)
    return torch.rand(groups, n, 3, *GRID, generator=generator)


def test_members_are_independent_and_groups_share_inputs() -> None:
    net = UNetQNet(GRID, 3, seeds=(0, 1, 2))
    x = states(4)
    together = net(x)
    for k in range(3):
        alone = UNetQNet(GRID, 3, seeds=(k,))
        torch.testing.assert_close(together[k], alone(x)[0], rtol=1e-5, atol=1e-6)
    own = net(states(4, groups=3))
    torch.testing.assert_close(own[1], UNetQNet(GRID, 3, seeds=(1,))(states(4, groups=3)[1:2])[0])


def test_parameters_in_several_tensors_act_as_their_concatenation() -> None:
    net = UNetQNet(GRID, 3, seeds=(0,))
    target = UNetQNet(GRID, 3, seeds=(5,)).params.detach()
    x = states(3)
    both = net(x, (net.params, target))
    torch.testing.assert_close(both, net(x, torch.cat([net.params, target])))
    assert both.shape == (2, 3, GRID[0] * GRID[1])


def test_td_gradient_gives_the_values_errors_and_gradient_of_autograd() -> None:
    net = UNetQNet(GRID, 3, AUX, seeds=(0, 1))
    x = states(5, groups=2)
    actions = torch.randint(0, GRID[0] * GRID[1], (2, 5))
    targets = torch.rand(2, 5)
    maps = torch.rand(2, 5, GRID[0] * GRID[1])
    free = torch.rand(2, 5, GRID[0] * GRID[1]) > 0.3
    aux = AuxiliaryTargets(maps, free, 3.0)
    q, td, grad = net.td_gradient(x, actions, targets, auxiliary=aux)
    # The independent check: the loss written out, differentiated by autograd.
    params = net.params.detach().clone().requires_grad_(True)
    out = net.outputs(x, params)
    q_ref = out[:, :, 0]
    td_ref = targets - q_ref.gather(-1, actions[..., None])[..., 0]
    aux_err = ((out[:, :, 1] - maps) ** 2 * free).sum(dim=(1, 2)) / free.sum(dim=(1, 2))
    loss = (td_ref**2).mean(dim=1).sum() + 3.0 * aux_err.sum()
    (expected,) = torch.autograd.grad(loss, params)
    torch.testing.assert_close(q, q_ref.detach())
    torch.testing.assert_close(td, td_ref.detach())
    torch.testing.assert_close(grad, expected)


def test_double_q_targets_are_finished_as_their_values() -> None:
    net = UNetQNet(GRID, 3, seeds=(0,))
    cells = GRID[0] * GRID[1]
    x = states(4)
    free = torch.ones(1, 4, cells, dtype=torch.bool)
    targets = DoubleQTargets(
        torch.rand(1, 4), torch.rand(1, 4, cells), torch.rand(1, 4, cells), free
    )
    actions = torch.zeros(1, 4, dtype=torch.int64)
    _, td_a, grad_a = net.td_gradient(x, actions, targets)
    _, td_b, grad_b = net.td_gradient(x, actions, targets.evaluate())
    assert torch.equal(td_a, td_b) and torch.equal(grad_a, grad_b)


def test_the_network_is_translation_equivariant_away_from_the_edges() -> None:
    side = 256  # the receptive field spans about 120 cells: keep it off the edges
    net = UNetQNet((side, side), 3, seeds=(0,))
    x = torch.zeros(1, 1, 3, side, side)
    x[0, 0, 0, 110:116, 110:116] = 1.0  # a block of obstacle cells
    x[0, 0, 1, 112, 120] = 1.0  # the robot
    shifted = torch.roll(x, shifts=(16, 16), dims=(3, 4))  # by the network's whole stride
    q = net(x)[0, 0].view(side, side)
    q_shifted = net(shifted)[0, 0].view(side, side)
    torch.testing.assert_close(q_shifted[116:140, 116:140], q[100:124, 100:124])


def test_bad_inputs_and_options_are_clear_errors() -> None:
    net = UNetQNet(GRID, 3, seeds=(0,))
    with pytest.raises(QNetError, match="do not fit"):
        net(torch.zeros(1, 2, 4, *GRID))
    with pytest.raises(QNetError, match="auxiliary head"):
        maps, free = torch.zeros(1, 2, 380), torch.ones(1, 2, 380, dtype=torch.bool)
        net.td_gradient(
            states(2), torch.zeros(1, 2, dtype=torch.int64), torch.zeros(1, 2),
            auxiliary=AuxiliaryTargets(maps, free, 1.0),
        )
    with pytest.raises(QNetError, match="not a cell"):
        net.td_gradient(states(1), torch.full((1, 1), 10_000), torch.zeros(1, 1))
    with pytest.raises(QNetError, match="positive widths"):
        UNetConfig(widths=(8, 0, 4, 4))
    with pytest.raises(QNetError, match="auxiliary head"):
        QNet((20, 20), 3).td_gradient(
            torch.zeros(1, 1, 3, 20, 20), torch.zeros(1, 1, dtype=torch.int64), torch.zeros(1, 1),
            auxiliary=object(),
        )


def test_make_network_builds_either_kind_by_name() -> None:
    assert isinstance(make_network(GRID, 3, "unet"), UNetQNet)
    assert make_network(GRID, 3, "unet-aux").config == UNET_PRESETS["unet-aux"]
    assert isinstance(make_network((20, 20), 3, "grid20"), QNet)
    assert isinstance(make_network((20, 20), 3, None), QNet)


def test_a_unet_policy_round_trips_and_impossible_layers_are_refused(tmp_path) -> None:
    net = UNetQNet(GRID, 3, AUX, seeds=(3,))
    world = WorldIdentity("house", "abc", GRID, 3, 0.02, 0.4, (0.0, 8.0, 0.0, 7.6))
    metadata = PolicyMetadata(world, network_to_dict(net.config), "smdp-rate", 10, 0.1, 0.1, "", "")
    save_policy(tmp_path / "u.pt", net.params[0], metadata)
    loaded = load_policy(tmp_path / "u.pt").network()
    assert isinstance(loaded, UNetQNet) and loaded.config == AUX
    torch.testing.assert_close(loaded(states(2)), net(states(2)))
    raw = {**network_to_dict(AUX), "widths": [8, -1, 4, 4]}
    with pytest.raises(CheckpointError, match="impossible network layers"):
        network_from_dict(raw)
    wrong = Policy(metadata, torch.zeros(7))
    with pytest.raises(CheckpointError, match="parameters"):
        wrong.network()
