"""The DPS-max Q-network: both backends equal the plain torch layers, masking, presets, capacity."""

import math
import os
import subprocess
import sys

import numpy as np
import pytest
import torch
import torch.nn.functional as F  # noqa: N812
from hypothesis import given, settings
from hypothesis import strategies as st

from csweep_mj.agents.qnet import (
    GRID20_CONFIG,
    PAPER_CONFIG,
    AdamStep,
    ConvSpec,
    DoubleQTargets,
    QNet,
    QNetConfig,
    QNetError,
    geometry,
    masked_argmax,
    masked_max,
    preset_for_grid,
)

SMALL = QNetConfig(
    conv1=ConvSpec(4, 4, 2, 1),
    pool=2,
    conv2=ConvSpec(3, 3, 2, 1),
    conv3=ConvSpec(5, 3, 1, 1),
    fc_units=7,
)


def reference_q(net: QNet, params_row: torch.Tensor, obs: torch.Tensor) -> torch.Tensor:
    """One member's Q-values from torch's own layers (NCHW, one layer call each).

    Independent of both backends: weights are re-laid out from the documented parameter layout,
    pooling is ``max_pool2d`` and upsampling ``F.interpolate(mode="nearest")``.
    """
    p = {name: t[0] for name, t in net.layout.split(params_row[None]).items()}
    cfg, sides = net.config, net.geo.sides
    h = obs
    for i, spec in enumerate((cfg.conv1, cfg.conv2, cfg.conv3), start=1):
        weight = p[f"conv{i}.weight"].permute(3, 2, 0, 1)  # (k, k, in, out) -> (out, in, k, k)
        h = F.relu(F.conv2d(h, weight, p[f"conv{i}.bias"], spec.stride, spec.padding))
        if i == 1:
            h = F.max_pool2d(h, cfg.pool)
    n = h.shape[0]
    flat = h.permute(0, 2, 3, 1).reshape(n, -1)  # cell-major, channel-minor
    h = F.relu(flat @ p["fc1.weight"] + p["fc1.bias"])
    h = F.relu(h @ p["fc2.weight"] + p["fc2.bias"])
    h4, w4 = sides[4]
    h = h.view(n, h4, w4, -1).permute(0, 3, 1, 2)
    for i, spec, side_out in (
        (3, cfg.conv3, sides[3]),
        (2, cfg.conv2, sides[2]),
        (1, cfg.conv1, sides[0]),
    ):
        if i == 1:
            h = F.interpolate(h, size=sides[1], mode="nearest")
        weight = p[f"deconv{i}.weight"].permute(0, 3, 1, 2)  # (in, k, k, out) -> (in, out, k, k)
        natural = [(s - 1) * spec.stride - 2 * spec.padding + spec.kernel for s in h.shape[2:]]
        extra = [o - s for o, s in zip(side_out, natural, strict=True)]
        h = F.conv_transpose2d(h, weight, p[f"deconv{i}.bias"], spec.stride, spec.padding, extra)
        if i != 1:
            h = F.relu(h)
    return h.reshape(n, -1)


@pytest.mark.parametrize(
    ("backend", "channels_last"), [("im2col", False), ("conv", True), ("conv", False)]
)
@pytest.mark.parametrize(
    ("config", "grid_shape", "channels"),
    [(GRID20_CONFIG, (20, 20), 3), (GRID20_CONFIG, (20, 20), 4), (SMALL, (13, 9), 3)],
)
def test_backends_equal_torch_layers_in_values_and_gradients(
    backend, channels_last, config, grid_shape, channels
):
    net = QNet(
        grid_shape, channels, config, seeds=(1, 2), backend=backend, channels_last=channels_last
    )
    obs = torch.rand(2, 3, channels, *grid_shape, generator=torch.Generator().manual_seed(0))
    q = net(obs)
    want = torch.stack([reference_q(net, net.params[k], obs[k]) for k in range(2)])
    torch.testing.assert_close(q, want, rtol=1e-5, atol=1e-6)
    weights = torch.rand(q.shape, generator=torch.Generator().manual_seed(1))
    (grad,) = torch.autograd.grad((q * weights).sum(), net.params)
    (want_grad,) = torch.autograd.grad((want * weights).sum(), net.params)
    torch.testing.assert_close(grad, want_grad, rtol=1e-4, atol=1e-6)


def test_paper_layers_on_the_300x300_costmap_match_the_paper_and_torch():
    net = QNet((300, 300), 3, "paper")
    assert net.geo.sides == ((300, 300), (99, 99), (49, 49), (23, 23), (10, 10))
    assert net.geo.bottleneck_size == 1600
    obs = torch.rand(1, 1, 3, 300, 300, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        q = net(obs)
        torch.testing.assert_close(
            q[0], reference_q(net, net.params[0], obs[0]), rtol=1e-5, atol=1e-6
        )
    assert q.shape == (1, 1, 90000)


@pytest.mark.kernels
def test_a_cpu_takes_the_compiled_backend_up_to_the_largest_measured_grid():
    cpu = torch.device("cpu")
    assert QNet((120, 120), 3).backend_for(cpu) == "im2col"  # the house at 0.25 m
    assert QNet((300, 300), 3).backend_for(cpu) == "im2col"  # the house at 0.1 m
    assert QNet((301, 300), 3).backend_for(cpu) == "conv"
    assert QNet((120, 120), 3, backend="conv").backend_for(cpu) == "conv"


@settings(max_examples=25, deadline=None)
@given(
    height=st.integers(8, 24),
    width=st.integers(8, 24),
    channels=st.integers(1, 4),
    groups=st.integers(1, 3),
    repeats=st.integers(1, 2),
    seed=st.integers(0, 1000),
)
def test_members_are_independent_and_groups_share_inputs(
    height, width, channels, groups, repeats, seed
):
    members = groups * repeats
    net = QNet((height, width), channels, SMALL, seeds=range(seed, seed + members))
    obs = torch.rand(
        groups, 2, channels, height, width, generator=torch.Generator().manual_seed(seed)
    )
    with torch.no_grad():
        q = net(obs)
        for m in range(members):
            alone = QNet((height, width), channels, SMALL, seeds=(seed + m,))
            torch.testing.assert_close(q[m], alone(obs[m % groups][None])[0], rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("backend", ["im2col", "conv"])
def test_parameters_in_several_tensors_act_as_their_concatenation(backend):
    net = QNet((13, 9), 3, SMALL, seeds=(1, 2), backend=backend)
    target = net.params.detach() + 0.01
    obs = torch.rand(2, 3, 3, 13, 9, generator=torch.Generator().manual_seed(3))
    with torch.no_grad():
        apart = net(obs, (net.params, target))
        joined = net(obs, torch.cat([net.params, target]))
    assert torch.equal(apart, joined)
    with pytest.raises(QNetError, match="do not fit"):
        net(obs, (net.params, target[:, :-1]))


def test_same_seed_same_weights_other_seed_other_weights():
    a, b, c = (QNet((20, 20), 3, seeds=(s,)).params for s in (5, 5, 6))
    assert torch.equal(a, b) and not torch.equal(a, c)


def test_presets_follow_the_grid_and_names():
    assert preset_for_grid((20, 20)) == "grid20" and preset_for_grid((300, 300)) == "paper"
    assert QNet((20, 20), 3).config == GRID20_CONFIG
    assert QNet((120, 100), 3).config == PAPER_CONFIG
    assert QNet((20, 20), 3, "grid20").geo.sides == ((20, 20), (10, 10), (5, 5), (3, 3), (3, 3))
    with pytest.raises(QNetError, match="unknown network preset"):
        QNet((20, 20), 3, "huge")


def test_grid_too_small_for_the_layers_is_a_clear_error():
    with pytest.raises(QNetError, match="too small"):
        geometry(PAPER_CONFIG, (20, 20), 3)
    with pytest.raises(QNetError, match="too small"):
        QNet((2, 2), 3)


def test_wrong_input_shapes_are_refused():
    net = QNet((20, 20), 3, seeds=(0, 1))
    with pytest.raises(QNetError, match="do not fit"):
        net(torch.zeros(2, 1, 4, 20, 20))
    with pytest.raises(QNetError, match="do not fit"):
        net(torch.zeros(3, 1, 3, 20, 20))  # 3 groups for 2 members
    with pytest.raises(QNetError, match="parameters"):
        net(torch.zeros(1, 1, 3, 20, 20), torch.zeros(1, 10))


def test_im2col_backend_refuses_inputs_its_compiled_loops_cannot_read():
    net = QNet((20, 20), 3, backend="im2col")
    with pytest.raises(QNetError, match="float32"):
        net(torch.zeros(1, 1, 3, 20, 20, dtype=torch.float64))
    with pytest.raises(QNetError, match="parameters only"):
        net(torch.zeros(1, 1, 3, 20, 20, requires_grad=True))


def test_im2col_backend_gives_bit_identical_values_and_gradients_on_every_call():
    net = QNet((20, 20), 3, seeds=(3, 4), backend="im2col")
    obs = torch.rand(2, 5, 3, 20, 20, generator=torch.Generator().manual_seed(2))
    weights = torch.rand(2, 5, 400, generator=torch.Generator().manual_seed(3))
    runs = []
    for _ in range(2):
        q = net(obs)
        (grad,) = torch.autograd.grad((q * weights).sum(), net.params)
        runs.append((q.detach(), grad))
    assert torch.equal(runs[0][0], runs[1][0]) and torch.equal(runs[0][1], runs[1][1])


@pytest.mark.parametrize(("config", "grid_shape"), [(GRID20_CONFIG, (20, 20)), (SMALL, (13, 9))])
def test_im2col_backend_over_many_sample_chunks_matches_torch_for_any_thread_count(
    config, grid_shape
):
    # 37 samples of 2 members: the compiled passes split each member's into tasks of 19 and 18.
    obs = torch.rand(2, 37, 3, *grid_shape, generator=torch.Generator().manual_seed(4))
    weights = torch.rand(2, 37, math.prod(grid_shape), generator=torch.Generator().manual_seed(5))
    runs = []
    for threads in (1, 2, 3):
        net = QNet(grid_shape, 3, config, seeds=(6, 7), backend="im2col", threads=threads)
        q = net(obs)
        (grad,) = torch.autograd.grad((q * weights).sum(), net.params)
        runs.append((q.detach(), grad))
    want = torch.stack([reference_q(net, net.params[k], obs[k]) for k in range(2)])
    (want_grad,) = torch.autograd.grad((want * weights).sum(), net.params)
    torch.testing.assert_close(runs[0][0], want, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(runs[0][1], want_grad, rtol=1e-4, atol=1e-5)
    for q, grad in runs[1:]:
        assert torch.equal(q, runs[0][0]) and torch.equal(grad, runs[0][1])


def gridworld_like_states(samples: int, grid_shape: tuple[int, int], seed: int) -> torch.Tensor:
    """(samples, 3, H, W) states shaped like the gridworld's: one obstacle grid shared by every
    sample, a one-hot robot cell, and a sparse uncertainty channel with values in (0, 1]."""
    gen = torch.Generator().manual_seed(seed)
    n_cells = math.prod(grid_shape)
    obs = torch.zeros(samples, 3, n_cells)
    obs[:, 0] = (torch.rand(n_cells, generator=gen) < 0.3).float()
    obs[torch.arange(samples), 1, torch.randint(0, n_cells, (samples,), generator=gen)] = 1.0
    seen = torch.rand(samples, n_cells, generator=gen) < 0.25
    obs[:, 2] = torch.where(seen, torch.rand(samples, n_cells, generator=gen) + 1e-3, 0.0)
    return obs.view(samples, 3, *grid_shape)


@pytest.mark.parametrize(("config", "grid_shape"), [(GRID20_CONFIG, (20, 20)), (SMALL, (13, 9))])
def test_im2col_backend_on_gridworld_like_states_matches_torch(config, grid_shape):
    # A shared obstacle grid and a one-hot robot channel take the first layer's shortcuts.
    obs = torch.stack([gridworld_like_states(37, grid_shape, seed) for seed in (8, 9)])
    weights = torch.rand(2, 37, math.prod(grid_shape), generator=torch.Generator().manual_seed(5))
    net = QNet(grid_shape, 3, config, seeds=(6, 7), backend="im2col")
    q = net(obs)
    (grad,) = torch.autograd.grad((q * weights).sum(), net.params)
    want = torch.stack([reference_q(net, net.params[k], obs[k]) for k in range(2)])
    (want_grad,) = torch.autograd.grad((want * weights).sum(), net.params)
    torch.testing.assert_close(q, want, rtol=1e-5, atol=1e-6)
    torch.testing.assert_close(grad, want_grad, rtol=1e-4, atol=1e-5)


def test_im2col_values_do_not_depend_on_the_other_samples_of_a_batch():
    state = gridworld_like_states(1, (20, 20), 10)
    uncertainty = state[0, 2].view(-1)
    uncertainty[uncertainty.nonzero()[5:, 0]] = 0.0  # 5 cells: this channel goes the sparse way too
    other_map = gridworld_like_states(1, (20, 20), 11)  # another obstacle grid
    dense = torch.rand(1, 3, 20, 20, generator=torch.Generator().manual_seed(12))
    net = QNet((20, 20), 3, seeds=(13,), backend="im2col")
    with torch.no_grad():
        alone = net(state[None])[0, 0]
        for batch, position in (
            (torch.cat([state, state]), 1),  # a repeated obstacle grid: its sums are copied
            (torch.cat([other_map, state]), 1),  # an obstacle grid unlike the previous one
            (torch.cat([state, dense]), 0),  # channels too full for the sparse way
        ):
            assert torch.equal(net(batch[None])[0, position], alone)


_PORTABLE_RUN = """
import sys, torch
from csweep_mj.agents.qnet import AdamStep, QNet, masked_argmax
obs, weights = torch.load(sys.argv[1])
net = QNet((20, 20), 3, seeds=(6, 7), backend="im2col", threads=2)
q = net(obs)
(grad,) = torch.autograd.grad((q * weights).sum(), net.params)
best = masked_argmax(q.detach(), obs[:, :, 0].flatten(2) < 0.5)
moments = torch.zeros(2, *net.params.shape)
for t in (1, 2):
    td_pass = net.td_gradient(
        obs, best, weights[:, :, t], adam=AdamStep(*moments, 1e-3, 0.9, 0.999, 1e-8, t)
    )
torch.save((q.detach(), grad, best, *td_pass, *moments, net.params.detach()), sys.argv[2])
"""


@pytest.mark.kernels
def test_portable_c_kernels_give_the_same_bits_as_the_avx2_ones(tmp_path):
    # CSWEEP_QNET_PORTABLE=1 keeps the plain C loops (what a CPU without AVX2 runs); both add the
    # same fused multiply-adds in the same order. On a CPU without AVX2 both runs are plain.
    sparse = torch.stack([gridworld_like_states(37, (20, 20), seed) for seed in (8, 9)])
    # The first member's first task (20 samples) with few uncertainty cells: all sparse ways run.
    sparse[0, :20, 2] *= sparse[0, :20, 2] > 0.95
    assert int((sparse[0, :20, 2].flatten(1) != 0).sum(1).max()) <= 16
    obs = torch.cat([sparse, torch.rand(2, 3, 3, 20, 20)], dim=1)
    weights = torch.rand(2, 40, 400, generator=torch.Generator().manual_seed(5))
    torch.save((obs, weights), tmp_path / "inputs.pt")
    results = []
    for portable in ("0", "1"):
        env = {**os.environ, "CSWEEP_QNET_PORTABLE": portable}
        out = tmp_path / f"out{portable}.pt"
        subprocess.run(
            [sys.executable, "-c", _PORTABLE_RUN, str(tmp_path / "inputs.pt"), str(out)],
            env=env,
            check=True,
        )
        results.append(torch.load(out))
    for fast, portable in zip(*results, strict=True):
        assert torch.equal(fast, portable)


def _td_batch(net, n, seed):
    generator = torch.Generator().manual_seed(seed)
    obs = torch.rand(net.members, n, net.in_channels, *net.grid_shape, generator=generator)
    actions = torch.randint(0, net.n_cells, (net.members, n), generator=generator)
    targets = torch.randn(net.members, n, generator=generator)
    return obs, actions, targets


@pytest.mark.parametrize("backend", ["im2col", "conv"])
def test_td_gradient_gives_the_values_errors_and_gradient_of_autograd(backend):
    net = QNet((13, 9), 3, SMALL, seeds=(1, 2), backend=backend)
    obs, actions, targets = _td_batch(net, 20, 8)
    ran = []
    q, td, grad = net.td_gradient(obs, actions, targets, meanwhile=lambda: ran.append(True))
    assert ran == [True]
    assert not (q.requires_grad or td.requires_grad or grad.requires_grad)
    want_q = net(obs)
    want_td = targets - want_q.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    (want_grad,) = torch.autograd.grad(want_td.square().mean(dim=1).sum(), net.params)
    torch.testing.assert_close(q, want_q.detach(), rtol=0, atol=0)
    torch.testing.assert_close(td, want_td.detach(), rtol=0, atol=0)
    torch.testing.assert_close(grad, want_grad, rtol=1e-6, atol=1e-7)


@pytest.mark.kernels
def test_td_gradient_is_the_same_on_any_number_of_threads():
    obs, actions, targets = _td_batch(QNet((20, 20), 3, seeds=(0, 1, 2)), 40, 3)
    results = [
        QNet((20, 20), 3, seeds=(0, 1, 2), backend="im2col", threads=threads).td_gradient(
            obs, actions, targets
        )
        for threads in (1, 2, 3)
    ]
    for result in results[1:]:
        for got, want in zip(result, results[0], strict=True):
            assert torch.equal(got, want)


@pytest.mark.kernels
@pytest.mark.parametrize(("grid", "config"), [((20, 20), None), ((13, 9), SMALL)])
def test_td_pass_gradient_is_the_backward_pass_of_its_loss_bit_for_bit(grid, config):
    # The TD pass adds, in its last layer, only the products that reach each action's cell; the
    # plain backward pass adds every product (the others by zero). The bits must not differ.
    net = QNet(grid, 3, config, seeds=(4, 5, 6), backend="im2col")
    obs, actions, targets = _td_batch(net, 37, 11)
    q, td, grad = net.td_gradient(obs, actions, targets)
    loss_grad = torch.zeros_like(q).scatter_(
        -1, actions.unsqueeze(-1), (td * (-2.0 / actions.shape[1])).unsqueeze(-1)
    )
    (want,) = torch.autograd.grad(net(obs), net.params, loss_grad)
    assert torch.equal(grad, want)


@pytest.mark.kernels
def test_max_pool_sends_the_gradient_to_the_first_of_tied_cells_as_torch():
    # conv1's weights zero: every pre-activation of a channel is its bias, so every pooling
    # window is a tie, and conv1's weight gradient shows which cell each window chose.
    net = QNet((20, 20), 3, seeds=(3,), backend="im2col")
    reference = QNet((20, 20), 3, seeds=(3,), backend="conv")
    with torch.no_grad():
        for model in (net, reference):
            model.layout.split(model.params)["conv1.weight"].zero_()
    obs = torch.rand(1, 6, 3, 20, 20, generator=torch.Generator().manual_seed(2))
    weights = torch.rand(1, 6, 400, generator=torch.Generator().manual_seed(3))
    grads = [
        torch.autograd.grad((model(obs) * weights).sum(), model.params)[0]
        for model in (net, reference)
    ]
    conv1 = [net.layout.split(g)["conv1.weight"] for g in grads]
    assert conv1[0].abs().sum() > 0
    torch.testing.assert_close(conv1[0], conv1[1], rtol=1e-4, atol=1e-6)


@pytest.mark.parametrize(
    ("members", "grid", "threads"),
    [(8, (20, 20), 2), (3, (13, 9), 2), (1, (20, 20), 1)],
    ids=["one-task-per-member", "tasks-summed-after", "one-thread"],
)
@pytest.mark.kernels
def test_the_td_pass_takes_torch_adams_step_bit_for_bit(members, grid, threads):
    # K * P is 0, 3 and 1 mod 8: torch's kernel takes the last ones one by one (and rounds
    # them otherwise), and targets of many sizes make the two ways' roundings differ.
    net = QNet(grid, 3, seeds=range(members), backend="im2col", threads=threads)
    reference = torch.nn.Parameter(net.params.detach().clone())
    optimizer = torch.optim.Adam([reference], lr=1e-3, fused=True)
    moments = torch.zeros(2, *net.params.shape)
    for t in range(1, 31):
        obs, actions, targets = _td_batch(net, 8, t)
        adam = AdamStep(*moments, 1e-3, 0.9, 0.999, 1e-8, t)
        _, _, grad = net.td_gradient(obs, actions, targets * 10 ** (t % 5), adam=adam)
        reference.grad = grad
        optimizer.step()
        state = optimizer.state[reference]
        assert torch.equal(net.params.detach(), reference.detach())
        assert torch.equal(moments[0], state["exp_avg"])
        assert torch.equal(moments[1], state["exp_avg_sq"])


def test_an_adam_step_in_the_td_pass_needs_the_im2col_backend_and_fitting_moments():
    net = QNet((20, 20), 3, backend="conv")
    moments = torch.zeros(2, *net.params.shape)
    with pytest.raises(QNetError, match="im2col"):
        net.td_gradient(*_td_batch(net, 2, 0), adam=AdamStep(*moments, 1e-3, 0.9, 0.999, 1e-8, 1))
    net = QNet((20, 20), 3, backend="im2col")
    with pytest.raises(QNetError, match="moments of shape"):
        net.td_gradient(
            *_td_batch(net, 2, 0), adam=AdamStep(*moments[:, :, 1:], 1e-3, 0.9, 0.999, 1e-8, 1)
        )


@pytest.mark.parametrize("backend", ["im2col", "conv"])
def test_an_empty_batch_gives_no_values_and_a_zero_gradient(backend):
    net = QNet((13, 9), 3, SMALL, seeds=(1, 2), backend=backend)
    q, td, grad = net.td_gradient(*_td_batch(net, 0, 1))
    assert q.shape == (2, 0, 13 * 9) and td.shape == (2, 0)
    assert torch.equal(grad, torch.zeros_like(net.params))


@pytest.mark.parametrize("backend", ["im2col", "conv"])
@pytest.mark.parametrize("action", [-1, 400])
def test_td_gradient_refuses_an_action_outside_the_grid(backend, action):
    net = QNet((20, 20), 3, backend=backend)
    obs, actions, targets = _td_batch(net, 4, 2)
    actions[0, 3] = action
    with pytest.raises(QNetError, match="not a cell"):
        net.td_gradient(obs, actions, targets)


def _double_q_targets(net, n, seed):
    # The next states' values as the trainer has them: rows 1.. of a (2K, 1 + N) pass.
    generator = torch.Generator().manual_seed(seed)
    k = net.members
    values = torch.randn(2 * k, 1 + n, net.n_cells, generator=generator)
    free = torch.rand(k, n, net.n_cells, generator=generator) > 0.4
    offset = torch.randn(k, n, generator=generator)
    return DoubleQTargets(offset, values[:k, 1:], values[k:, 1:], free)


@pytest.mark.parametrize("backend", ["im2col", "conv"])
def test_double_q_targets_finished_in_the_pass_equal_their_values(backend):
    net = QNet((20, 20), 3, seeds=(1, 2, 3), backend=backend)
    obs, actions, _ = _td_batch(net, 21, 4)
    targets = _double_q_targets(net, 21, 5)
    want_y = targets.offset + targets.q_next_target.gather(
        -1, masked_argmax(targets.q_next_online, targets.next_free).unsqueeze(-1)
    ).squeeze(-1)
    torch.testing.assert_close(targets.evaluate(), want_y, rtol=0, atol=0)
    deferred = net.td_gradient(obs, actions, targets)
    given = net.td_gradient(obs, actions, want_y)
    for got, want in zip(deferred, given, strict=True):
        assert torch.equal(got, want)


@pytest.mark.parametrize("backend", ["im2col", "conv"])
def test_td_gradient_refuses_a_next_state_without_a_free_cell_and_keeps_its_parameters(backend):
    net = QNet((20, 20), 3, seeds=(1, 2), backend=backend)
    obs, actions, _ = _td_batch(net, 5, 4)
    targets = _double_q_targets(net, 5, 6)
    targets.next_free[1, 3] = False
    before = net.params.detach().clone()
    moments = torch.zeros(2, *net.params.shape)
    adam = AdamStep(*moments, 1e-3, 0.9, 0.999, 1e-8, 1) if backend == "im2col" else None
    with pytest.raises(QNetError, match="no free cell"):
        net.td_gradient(obs, actions, targets, adam=adam)
    assert torch.equal(net.params.detach(), before)
    assert not moments.any()


def test_double_q_targets_of_the_wrong_shape_are_refused():
    net = QNet((20, 20), 3, seeds=(1, 2))
    obs, actions, _ = _td_batch(net, 5, 4)
    targets = _double_q_targets(net, 5, 6)
    short = DoubleQTargets(
        targets.offset, targets.q_next_online[:, :4], targets.q_next_target, targets.next_free
    )
    with pytest.raises(QNetError, match="next-state values"):
        net.td_gradient(obs, actions, short)


def _pass_in_a_child(net, obs, want, out):
    out.put(torch.equal(net(obs), want))


@pytest.mark.kernels
def test_a_forked_child_runs_passes_on_threads_of_its_own():
    # The compiled passes keep their threads from pass to pass; a child forked after a pass has
    # none of them and must start its own, not wait for the parent's.
    import multiprocessing

    net = QNet((20, 20), 3, seeds=(1, 2, 3), threads=2)
    obs = torch.rand(3, 20, 3, 20, 20, generator=torch.Generator().manual_seed(4))
    with torch.no_grad():
        want = net(obs)
        context = multiprocessing.get_context("fork")
        out = context.Queue()
        child = context.Process(target=_pass_in_a_child, args=(net, obs, want, out))
        child.start()
        child.join(timeout=60)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive and child.exitcode == 0
    assert out.get(timeout=5)


def test_passes_of_two_networks_on_two_python_threads_give_their_own_values():
    # One pass at a time has the kept threads; the other starts threads of its own.
    import threading

    nets = [QNet((20, 20), 3, seeds=(s, s + 1), threads=2) for s in (1, 5)]
    obs = torch.rand(2, 24, 3, 20, 20, generator=torch.Generator().manual_seed(6))
    with torch.no_grad():
        wants = [net(obs) for net in nets]
        results: list[list[bool]] = [[], []]

        def run(i: int) -> None:
            for _ in range(20):
                results[i].append(torch.equal(nets[i](obs), wants[i]))

        threads = [threading.Thread(target=run, args=(i,)) for i in (0, 1)]
        for thread in threads:
            thread.start()
        for thread in threads:
            thread.join(timeout=120)
    assert results == [[True] * 20, [True] * 20]


@pytest.mark.kernels
def test_a_pass_of_the_network_is_refused_while_its_own_pass_runs():
    net = QNet((20, 20), 3, backend="im2col")
    batch = _td_batch(net, 4, 2)
    with pytest.raises(QNetError, match="while its own pass runs"):
        net.td_gradient(*batch, meanwhile=lambda: net(batch[0]))


@pytest.mark.kernels
def test_td_gradient_finishes_its_pass_when_meanwhile_fails():
    net = QNet((20, 20), 3, backend="im2col", threads=2)
    batch = _td_batch(net, 32, 2)
    want = net.td_gradient(*batch)

    def fail() -> None:
        raise RuntimeError("meanwhile failed")

    with pytest.raises(RuntimeError, match="meanwhile failed"):
        net.td_gradient(*batch, meanwhile=fail)
    for got, expected in zip(net.td_gradient(*batch), want, strict=True):
        assert torch.equal(got, expected)


def test_im2col_backward_runs_once_per_forward_pass():
    # Its saved activations are handed back to the next pass after the first backward.
    net = QNet((20, 20), 3, backend="im2col")
    q = net(torch.rand(1, 2, 3, 20, 20))
    q.sum().backward(retain_graph=True)
    with pytest.raises(QNetError, match="once"):
        q.sum().backward()


def test_im2col_backend_refuses_parameters_changed_between_forward_and_backward():
    net = QNet((20, 20), 3, backend="im2col")
    q = net(torch.rand(1, 2, 3, 20, 20))
    with torch.no_grad():
        net.params.add_(1.0)
    with pytest.raises(RuntimeError, match="modified by an inplace operation"):
        q.sum().backward()


def _upsampling_layers(first: ConvSpec) -> QNetConfig:
    return QNetConfig(
        conv1=first, pool=2, conv2=ConvSpec(8, 3, 2, 1), conv3=ConvSpec(8, 3, 1, 1), fc_units=16
    )


def test_stride2_3x3_first_layer_would_tie_cells_two_apart_and_4x4_does_not():
    obs = torch.rand(1, 4, 3, 20, 20, generator=torch.Generator().manual_seed(0))
    with torch.no_grad():
        tied = QNet((20, 20), 3, _upsampling_layers(ConvSpec(8, 3, 2, 1)))(obs)[0].view(4, 20, 20)
        free = QNet((20, 20), 3, _upsampling_layers(ConvSpec(8, 4, 2, 1)))(obs)[0].view(4, 20, 20)
    # Rows 4M and 4M + 2 (M = 0..3, inside the map) always agree with a 3x3 kernel.
    for row in (0, 4, 8, 12):
        torch.testing.assert_close(tied[:, row], tied[:, row + 2])
        assert not torch.allclose(free[:, row], free[:, row + 2])


def test_grid20_network_learns_a_one_cell_peak_anywhere():
    torch.manual_seed(0)
    net = QNet((20, 20), 3)
    optimizer = torch.optim.Adam(net.parameters(), lr=1e-3)
    obs = torch.rand(1, 16, 3, 20, 20, generator=torch.Generator().manual_seed(0))
    target = torch.zeros(400)
    cell = 9 * 20 + 10
    target[cell] = 1.0
    for _ in range(400):
        loss = (net(obs)[0] - target).square().mean()
        optimizer.zero_grad()
        loss.backward()
        optimizer.step()
    with torch.no_grad():
        q = net(obs)[0]
    assert (q.argmax(dim=1) == cell).all()
    assert (q[:, cell] - q.topk(2, dim=1).values[:, 1] > 0.5).all()


q_values = st.floats(allow_nan=True, allow_infinity=True, width=32)


@settings(max_examples=200, deadline=None)
@given(data=st.data(), n_cells=st.integers(1, 40), batch=st.integers(1, 4))
def test_masked_argmax_picks_the_best_free_cell_never_an_obstacle(data, n_cells, batch):
    q = torch.tensor(
        data.draw(
            st.lists(
                st.lists(q_values, min_size=n_cells, max_size=n_cells),
                min_size=batch,
                max_size=batch,
            )
        )
    )
    free_list = data.draw(st.lists(st.booleans(), min_size=n_cells, max_size=n_cells).filter(any))
    free = torch.tensor(free_list)
    best = masked_argmax(q, free)
    assert best.shape == (batch,)
    for b in range(batch):
        cell = int(best[b])
        assert free[cell]
        values = [
            (-math.inf if math.isnan(v) else v)
            for v, f in zip(q[b].tolist(), free_list, strict=True)
            if f
        ]
        got = -math.inf if math.isnan(q[b, cell]) else float(q[b, cell])
        assert got == max(values)
    torch.testing.assert_close(
        masked_max(q, free), q.gather(1, best[:, None])[:, 0], equal_nan=True
    )
    # The compiled pass (CPU float32; eight cells at a time and the rest one by one) and the
    # torch operations (any other dtype) tie-break alike.
    assert torch.equal(best, masked_argmax(q.double(), free))


def test_masked_argmax_ranks_plus_inf_above_the_largest_finite_value():
    big = torch.finfo(torch.float32).max
    q = torch.tensor([[big, math.inf, 0.0], [math.inf, big, math.nan]])
    assert masked_argmax(q, torch.ones(3, dtype=torch.bool)).tolist() == [1, 0]


def test_masked_argmax_with_every_free_value_minus_inf_picks_the_first_free_cell():
    q = torch.tensor([[5.0, -math.inf, math.nan, -math.inf], [-math.inf] * 4])
    free = torch.tensor([[False, True, True, True], [False, False, False, True]])
    assert masked_argmax(q, free).tolist() == [1, 3]


def test_masked_argmax_refuses_masks_it_cannot_use():
    q = torch.zeros(2, 3)
    with pytest.raises(QNetError, match="no free cell"):
        masked_argmax(q, torch.tensor([[True, False, False], [False, False, False]]))
    with pytest.raises(QNetError, match="bool"):
        masked_argmax(q, torch.ones(3))
    with pytest.raises(QNetError, match="cells"):
        masked_argmax(q, torch.ones(4, dtype=torch.bool))


def test_network_on_a_walled_map_never_prefers_a_wall_when_masked():
    net = QNet((20, 20), 3, seeds=(3,))
    blocked = np.zeros((20, 20), dtype=bool)
    blocked[0, :] = blocked[-1, :] = blocked[:, 0] = blocked[:, -1] = True
    obs = torch.rand(1, 64, 3, 20, 20, generator=torch.Generator().manual_seed(2))
    obs[:, :, 0] = torch.from_numpy(blocked.astype(np.float32))
    with torch.no_grad():
        q = net(obs)[0]
        q[:, torch.from_numpy(blocked.ravel())] += 1e6  # walls made the most attractive
        best = masked_argmax(q, torch.from_numpy(~blocked.ravel()))
    assert not blocked.ravel()[best.numpy()].any()
