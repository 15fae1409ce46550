"""Deep R-learning: the update rule by hand, the replay buffer, the protocol, resume, learning."""

import dataclasses
import io
import json
import math
import re

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st
from kill_after import KillAfter

from csweep_mj.agents import _replay_kernels
from csweep_mj.agents.checkpoint import load_policy
from csweep_mj.agents.dps_max import DpsMaxAgent
from csweep_mj.agents.errors import RLearningError
from csweep_mj.agents.overlap import r_learning_gradient, r_learning_step
from csweep_mj.agents.progress import ConsoleProgress, ProgressStats, format_stats
from csweep_mj.agents.qnet import ConvSpec, QNet, QNetConfig, masked_argmax
from csweep_mj.agents.r_learning import (
    double_q_targets,
    next_state_values,
    r_learning_update,
    rho_update,
)
from csweep_mj.agents.replay import ReplayBuffer, TensorBatch
from csweep_mj.agents.trainer import GroupTrainer, RLearningConfig, train
from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.gridworld import GridWorldSpec, make_gridworld

TINY_MAP = "########\n" + "#......#\n" * 6 + "########\n"
SMALL_NET = QNetConfig(
    conv1=ConvSpec(4, 4, 2, 1),
    pool=2,
    conv2=ConvSpec(4, 3, 2, 1),
    conv3=ConvSpec(4, 3, 1, 1),
    fc_units=8,
)


def t64(values) -> torch.Tensor:
    return torch.tensor(values, dtype=torch.float64)


# -- lines 8-14 on a hand-made batch ---------------------------------------------------------------

Q_NEXT_ONLINE = t64([[[1, 5, 2, 0], [0, 0, 3, 9], [2, 2, 1, 1]]])
Q_NEXT_TARGET = t64([[[0.5, 0.25, 4, 8], [1, 2, 0.75, 100], [-1, 3, 3, 3]]])
NEXT_FREE = torch.tensor([[[True] * 4, [True, True, True, False], [True] * 4]])
# Double DQN: argmax of the online values over free cells = cells 1, 2 (9 is a wall), 0 (tie:
# first), read from the target values: 0.25, 0.75, -1.
REWARDS, DETECTIONS, DURATIONS = t64([[0.1, -0.2, 0.3]]), t64([[1, 0, 2]]), t64([[4, 2, 5]])


def test_telescoping_target_is_reward_minus_rho_plus_double_dqn_value():
    y = double_q_targets(
        "telescoping",
        REWARDS,
        DETECTIONS,
        DURATIONS,
        t64([0.05]),
        Q_NEXT_ONLINE,
        Q_NEXT_TARGET,
        NEXT_FREE,
    ).evaluate()
    torch.testing.assert_close(y, t64([[0.1 - 0.05 + 0.25, -0.2 - 0.05 + 0.75, 0.3 - 0.05 - 1]]))


def test_smdp_rate_target_charges_rho_per_second():
    y = double_q_targets(
        "smdp-rate",
        REWARDS,
        DETECTIONS,
        DURATIONS,
        t64([0.05]),
        Q_NEXT_ONLINE,
        Q_NEXT_TARGET,
        NEXT_FREE,
    ).evaluate()
    torch.testing.assert_close(y, t64([[1 - 0.2 + 0.25, 0 - 0.1 + 0.75, 2 - 0.25 - 1]]))


def test_rho_moves_by_the_mean_td_error_of_near_greedy_entries():
    td, near = t64([[0.2, -0.4, 0.1]]), torch.tensor([[True, False, True]])
    for rule in ("auto", "td-error"):
        rho, used = rho_update(
            "telescoping", rule, t64([0.05]), td, near, REWARDS, DETECTIONS, DURATIONS, 1e-4
        )
        torch.testing.assert_close(rho, t64([0.05 + 1e-4 * (0.2 + 0.1) / 2]))
        assert used.tolist() == [2]


def test_observed_rule_moves_rho_towards_the_near_greedy_mean_reward_without_q():
    near = torch.tensor([[True, False, True]])
    rhos = [
        rho_update(
            "telescoping", "observed", t64([0.05]), td, near, REWARDS, DETECTIONS, DURATIONS, 0.1
        )[0]
        for td in (t64([[0.2, -0.4, 0.1]]), t64([[-9.0, 9.0, -9.0]]))
    ]
    torch.testing.assert_close(rhos[0], t64([0.05 + 0.1 * ((0.1 + 0.3) / 2 - 0.05)]))
    torch.testing.assert_close(rhos[0], rhos[1])  # the TD errors play no part


def test_smdp_rate_rho_moves_towards_the_near_greedy_detection_rate():
    td, near = t64([[0.2, -0.4, 0.1]]), torch.tensor([[True, False, True]])
    for rule in ("auto", "observed"):
        rho, _ = rho_update(
            "smdp-rate", rule, t64([0.05]), td, near, REWARDS, DETECTIONS, DURATIONS, 0.1
        )
        torch.testing.assert_close(rho, t64([0.05 + 0.1 * ((1 + 2) / (4 + 5) - 0.05)]))


def test_differential_rule_moves_rho_by_the_td_errors_of_every_entry():
    td, near = t64([[0.2, -0.4, 0.1]]), torch.tensor([[False, False, True]])
    rho, used = rho_update(
        "telescoping", "differential", t64([0.05]), td, near, REWARDS, DETECTIONS, DURATIONS, 0.1
    )
    torch.testing.assert_close(rho, t64([0.05 + 0.1 * (0.2 - 0.4 + 0.1) / 3]))
    assert used.tolist() == [3]
    rho, _ = rho_update(
        "smdp-rate", "differential", t64([0.05]), td, near, REWARDS, DETECTIONS, DURATIONS, 0.1
    )
    torch.testing.assert_close(rho, t64([0.05 + 0.1 * (0.2 - 0.4 + 0.1) / (4 + 2 + 5)]))
    assert RLearningConfig(reward="smdp-rate", rho_rule="differential").rho_rule == "differential"


def test_smdp_rate_with_the_td_error_rule_or_an_unknown_rule_is_refused():
    with pytest.raises(RLearningError, match="observed rate"):
        RLearningConfig(reward="smdp-rate", rho_rule="td-error")
    with pytest.raises(RLearningError, match="unknown rho rule"):
        RLearningConfig(rho_rule="median")


@pytest.mark.parametrize(
    ("mode", "rule"),
    [("telescoping", "td-error"), ("telescoping", "observed"), ("smdp-rate", "observed")],
)
def test_rho_is_unchanged_when_no_entry_is_near_greedy(mode, rule):
    none = torch.zeros(2, 3, dtype=torch.bool)
    near = torch.tensor([[False, True, False], [False, False, False]])
    td = t64([[1, 2, 3], [4, 5, 6]])
    r, d, tau = t64([[1, 1, 1], [1, 1, 1]]), t64([[1, 1, 1], [1, 1, 1]]), t64([[2, 2, 2]] * 2)
    rho, used = rho_update(mode, rule, t64([0.3, 0.7]), td, none, r, d, tau, 0.5)
    torch.testing.assert_close(rho, t64([0.3, 0.7]))
    rho, used = rho_update(mode, rule, t64([0.3, 0.7]), td, near, r, d, tau, 0.5)
    assert rho[1] == 0.7 and rho[0] != 0.3 and used.tolist() == [1, 0]


def _random_batch(net: QNet, batch_size: int, seed: int) -> TensorBatch:
    g = torch.Generator().manual_seed(seed)
    k, (h, w), c = net.members, net.grid_shape, net.in_channels
    free = torch.rand(k, batch_size, h * w, generator=g) > 0.2
    free[..., 0] = True
    return TensorBatch(
        obs=torch.rand(k, batch_size, c, h, w, generator=g),
        actions=masked_argmax(torch.rand(k, batch_size, h * w, generator=g), free),
        rewards=torch.randn(k, batch_size, generator=g) * 0.1,
        detections=torch.randint(0, 2, (k, batch_size), generator=g).float(),
        durations_s=torch.randint(1, 9, (k, batch_size), generator=g).float(),
        next_obs=torch.rand(k, batch_size, c, h, w, generator=g),
        free=free,
        next_free=torch.rand(k, batch_size, h * w, generator=g) > 0.3,
    )


def _independent_targets(
    twin: QNet, target: torch.Tensor, batch: TensorBatch, rho: torch.Tensor, mode: str
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Lines 8-9 by hand: ``(Q(s, .), Q(s, a), y)``, the first two with gradient."""
    q_all = twin(batch.obs)
    q_taken = q_all.gather(2, batch.actions[..., None])[..., 0]
    with torch.no_grad():
        best_next = masked_argmax(twin(batch.next_obs), batch.next_free)
        q_max = twin(batch.next_obs, target).gather(2, best_next[..., None])[..., 0]
    gain = batch.rewards if mode == "telescoping" else batch.detections
    cost = rho[:, None] if mode == "telescoping" else rho[:, None] * batch.durations_s
    return q_all, q_taken, gain - cost + q_max


@pytest.mark.parametrize("backend", ["im2col", "conv"])
@pytest.mark.parametrize("mode", ["telescoping", "smdp-rate"])
def test_update_takes_one_adam_step_on_the_squared_td_error_and_syncs_every_tau(mode, backend):
    config = RLearningConfig(reward=mode, learning_rate=1e-3, delta=0.05, target_sync_steps=3)
    net = QNet((8, 8), 3, SMALL_NET, seeds=(0, 1), backend=backend)
    target = net.params.detach().clone() + 0.01
    optimizer = torch.optim.Adam([net.params], lr=config.learning_rate)
    batch = _random_batch(net, 6, seed=0)
    batch.next_free[..., 5] = True
    rho = torch.tensor([0.02, -0.01])
    before = net.params.detach().clone()

    # The independent computation, from a copy of the weights before the step.
    twin = QNet((8, 8), 3, SMALL_NET, seeds=(0, 1))
    q_all, q_taken, y = _independent_targets(twin, target, batch, rho, mode)
    want_td = y - q_taken
    (grad,) = torch.autograd.grad(want_td.square().mean(dim=1).sum(), twin.params)

    result = r_learning_update(net, target, optimizer, batch, rho, 2, config)
    torch.testing.assert_close(result.td_errors, want_td.detach())
    torch.testing.assert_close(result.loss, want_td.detach().square().mean(dim=1))
    # Adam's first step moves every weight by lr * g / (|g| + eps).
    step = config.learning_rate * grad / (grad.abs() + 1e-8)
    torch.testing.assert_close(net.params.detach(), before - step, rtol=0, atol=1e-6)
    best_now = torch.where(batch.free, q_all.detach(), -math.inf).max(dim=2).values
    assert torch.equal(result.near_greedy, (q_taken.detach() - best_now).abs() < config.delta)
    assert not torch.equal(target, net.params.detach())  # step 2: no sync
    r_learning_update(net, target, optimizer, batch, rho, 3, config)
    assert torch.equal(target, net.params.detach())  # step 3 = tau: synced


@pytest.mark.parametrize("backend", ["im2col", "conv"])
def test_the_conservative_penalty_joins_line_10s_loss_and_lowers_cells_the_data_never_chose(
    backend,
):
    config = RLearningConfig(reward="smdp-rate", learning_rate=1e-3, target_sync_steps=50)
    weight = 2.0
    net = QNet((8, 8), 3, SMALL_NET, seeds=(0, 1), backend=backend)
    target = net.params.detach().clone()
    optimizer = torch.optim.Adam([net.params], lr=config.learning_rate)
    batch = _random_batch(net, 6, seed=1)
    batch.next_free[..., 5] = True
    rho = torch.tensor([0.02, -0.01])
    before = net.params.detach().clone()

    # The independent computation: autograd through CQL(H)'s loss on a twin of the weights.
    twin = QNet((8, 8), 3, SMALL_NET, seeds=(0, 1))
    q_all, q_taken, y = _independent_targets(twin, target, batch, rho, "smdp-rate")
    spread = torch.logsumexp(torch.where(batch.free, q_all, -math.inf), dim=2)
    loss = (y - q_taken).square().mean(dim=1) + weight * (spread - q_taken).mean(dim=1)
    (grad,) = torch.autograd.grad(loss.sum(), twin.params)

    r_learning_update(net, target, optimizer, batch, rho, 1, config, conservative_weight=weight)
    step = config.learning_rate * grad / (grad.abs() + 1e-8)
    torch.testing.assert_close(net.params.detach(), before - step, rtol=0, atol=1e-6)

    # Trained on the batch alone, the penalised network rates the cells the batch never chose
    # lower against the chosen ones than the unpenalised one does.
    def gap_after_training(w: float) -> float:
        trained = QNet((8, 8), 3, SMALL_NET, seeds=(0, 1), backend=backend)
        its_target = trained.params.detach().clone()
        adam = torch.optim.Adam([trained.params], lr=config.learning_rate)
        for t in range(1, 201):
            r_learning_update(
                trained, its_target, adam, batch, rho, t, config, conservative_weight=w
            )
        with torch.no_grad():
            q = trained(batch.obs)
        unchosen = batch.free.clone()
        unchosen.scatter_(2, batch.actions[..., None], False)
        best_unchosen = torch.where(unchosen, q, -math.inf).max(dim=2).values
        return float((best_unchosen - q.gather(2, batch.actions[..., None])[..., 0]).mean())

    assert gap_after_training(weight) < gap_after_training(0.0) - 0.1


@pytest.mark.parametrize("backend", ["im2col", "conv"])
def test_an_update_whose_pass_steps_adam_gives_torchs_parameters_bit_for_bit(backend):
    config = RLearningConfig(learning_rate=1e-3, target_sync_steps=2)
    nets = [QNet((8, 8), 3, SMALL_NET, seeds=(0, 1), backend=backend) for _ in range(2)]
    targets = [net.params.detach().clone() for net in nets]
    optimizers = [torch.optim.Adam([net.params], lr=1e-3, fused=True) for net in nets]
    rho = torch.tensor([0.02, -0.01])
    for step in (1, 2, 3):
        batch = _random_batch(nets[0], 6, seed=step)
        by_torch = r_learning_update(nets[0], targets[0], optimizers[0], batch, rho, step, config)
        q_next = next_state_values(nets[1], targets[1], batch.next_obs)
        gradient = r_learning_gradient(
            nets[1], batch, *q_next, rho, config, optimizer=optimizers[1]
        )
        assert gradient.stepped == (backend == "im2col")
        in_pass = r_learning_step(
            nets[1], targets[1], optimizers[1], batch, gradient, rho, step, config
        )
        assert torch.equal(nets[0].params, nets[1].params)
        assert torch.equal(targets[0], targets[1])
        assert torch.equal(by_torch.rho, in_pass.rho)
        states = [optimizers[i].state[nets[i].params] for i in (0, 1)]
        for name in ("step", "exp_avg", "exp_avg_sq"):
            assert torch.equal(states[0][name], states[1][name])


# -- replay buffer ---------------------------------------------------------------------------------


def _walk(world, n_steps: int, seed: int, reset_every: int):
    """(obs, free, action, reward, detections, duration, next_obs, next_free, is_reset) steps."""
    rng = np.random.default_rng(seed)
    out = []
    obs, info = None, None
    for i in range(n_steps):
        first = i % reset_every == 0
        if first:
            obs, info = world.reset(seed=int(rng.integers(1000)))
        action = int(rng.choice(world.free_cells))
        nxt, reward, _, _, ninfo = world.step(action)
        out.append(
            (
                obs,
                info["action_mask"],
                action,
                reward,
                ninfo["detections"],
                ninfo["duration_s"],
                nxt,
                ninfo["action_mask"],
                first,
            )
        )
        obs, info = nxt, ninfo
    return out


def _fill(buffer: ReplayBuffer, steps) -> None:
    for obs, free, action, reward, det, dur, nxt, nfree, first in steps:
        if first:
            buffer.begin(obs, free)
        buffer.add(action, reward, det, dur, nxt, nfree)


def _key(obs, action, nxt) -> bytes:
    return np.asarray(obs, np.float32).tobytes() + action.to_bytes(4) + nxt.tobytes()


@settings(max_examples=10, deadline=None)
@given(seed=st.integers(0, 10_000), reset_every=st.integers(1, 7), person=st.booleans())
def test_replay_buffer_gives_back_exactly_the_stored_transitions(seed, reset_every, person):
    world = make_gridworld("person" if person else "binomial", 1, 0, person_channel=person)
    steps = _walk(world, 40, seed, reset_every)
    buffer = ReplayBuffer(64, world.grid_shape, world.observation_space.shape[0], obs_capacity=128)
    _fill(buffer, steps)
    assert len(buffer) == 40
    stored = {_key(s[0], s[2], s[6]): s for s in steps}
    # 2,000 draws with replacement: a stored transition is missed with probability < 1e-20.
    batch = buffer.sample(np.random.default_rng(seed), 2000)
    seen = set()
    for j in range(2000):
        key = _key(batch.obs[j], int(batch.actions[j]), batch.next_obs[j])
        _, free, _, reward, det, dur, _, nfree, _ = stored[key]
        assert batch.rewards[j] == np.float32(reward) and batch.detections[j] == det
        assert batch.durations_s[j] == dur
        assert np.array_equal(batch.free[j], free) and np.array_equal(batch.next_free[j], nfree)
        seen.add(key)
    assert len(seen) == len(stored)
    assert batch.obs.dtype == np.float32 and batch.obs.shape == (2000, *steps[0][0].shape)


def test_replay_buffer_keeps_the_newest_transitions_and_drops_overwritten_states():
    world = make_gridworld("binomial", 1, 0)
    steps = _walk(world, 30, seed=1, reset_every=10)
    buffer = ReplayBuffer(8, world.grid_shape, 3)
    _fill(buffer, steps)
    assert len(buffer) == 8
    newest = {_key(s[0], s[2], s[6]) for s in steps[-8:]}
    batch = buffer.sample(np.random.default_rng(0), 200)
    assert {_key(batch.obs[j], int(batch.actions[j]), batch.next_obs[j]) for j in range(200)} == (
        newest
    )
    # Only 4 observation slots: each transition needs its state kept, so at most 3 survive.
    cramped = ReplayBuffer(8, world.grid_shape, 3, obs_capacity=4)
    _fill(cramped, steps)
    assert len(cramped) == 3
    batch = cramped.sample(np.random.default_rng(0), 100)
    newest = {_key(s[0], s[2], s[6]) for s in steps[-3:]}
    assert {_key(batch.obs[j], int(batch.actions[j]), batch.next_obs[j]) for j in range(100)} == (
        newest
    )


def test_replay_buffer_state_round_trips_and_float16_rounds_finely():
    world = make_gridworld("periodic", 1, 0)
    steps = _walk(world, 25, seed=2, reset_every=6)
    a = ReplayBuffer(16, world.grid_shape, 3, dtype=np.float16)
    _fill(a, steps)
    b = ReplayBuffer(16, world.grid_shape, 3, dtype=np.float16)
    b.load_state_dict(a.state_dict())
    x, y = a.sample(np.random.default_rng(5), 32), b.sample(np.random.default_rng(5), 32)
    assert all(np.array_equal(getattr(x, f), getattr(y, f)) for f in x.__dataclass_fields__)
    exact = ReplayBuffer(16, world.grid_shape, 3)
    _fill(exact, steps)
    z = exact.sample(np.random.default_rng(5), 32)
    assert np.abs(z.obs - x.obs).max() <= 2.0**-11 and not np.array_equal(z.obs, x.obs)
    with pytest.raises(RLearningError, match="does not fit"):
        ReplayBuffer(16, world.grid_shape, 3).load_state_dict(a.state_dict())


def test_compiled_decoding_widens_every_float16_as_numpy_does():
    # All 65,536 half-precision bit patterns (zeros, subnormals, infinities, NaN payloads) as
    # the remaining channel of 164 states of 400 cells; their bits must equal numpy's.
    dynamic = np.arange(2**16, dtype=np.uint32).astype(np.uint16)
    dynamic = np.concatenate([dynamic, np.zeros(164 * 400 - dynamic.size, np.uint16)])
    dynamic = dynamic.view(np.float16).reshape(164, 1, 400)
    obstacles = (np.arange(2 * 400).reshape(2, 400) % 3 == 0).astype(np.float32)
    static_id = (np.arange(164) % 2).astype(np.int32)
    robot = ((np.arange(164) * 37) % 400).astype(np.int32)
    slots = np.arange(164, dtype=np.int64)[::-1].copy()
    out = np.empty((164, 3, 400), np.float32)
    _replay_kernels.decode(out, 3, 400, obstacles, static_id, robot, dynamic, 1, slots)
    want_robot = np.zeros((164, 400), np.float32)
    want_robot[np.arange(164), robot[slots]] = 1.0
    assert np.array_equal(out[:, 0], obstacles[static_id[slots]])
    assert np.array_equal(out[:, 1], want_robot)
    widened = dynamic[slots, 0].astype(np.float32)
    assert np.array_equal(out[:, 2].view(np.uint32), widened.view(np.uint32))
    with pytest.raises(ValueError, match="out of range"):
        _replay_kernels.decode(out, 3, 400, obstacles, static_id, robot, dynamic, 1, slots + 1)
    with pytest.raises(ValueError, match="wrong sizes"):
        _replay_kernels.decode(out[1:], 3, 400, obstacles, static_id, robot, dynamic, 1, slots)


def test_replay_buffer_refuses_misuse():
    world = make_gridworld("periodic", 1, 0)
    obs, info = world.reset(seed=0)
    buffer = ReplayBuffer(4, world.grid_shape, 3)
    with pytest.raises(RLearningError, match="before begin"):
        buffer.add(0, 0.0, 0, 1.0, obs, info["action_mask"])
    with pytest.raises(RLearningError, match="empty"):
        buffer.sample(np.random.default_rng(0), 1)
    bad = obs.copy()
    bad[1] = 0.0
    with pytest.raises(RLearningError, match="one-hot"):
        buffer.begin(bad, info["action_mask"])
    with pytest.raises(RLearningError, match="shape"):
        buffer.begin(obs[:2], info["action_mask"])


# -- configuration, agent, progress ---------------------------------------------------------------


@pytest.mark.parametrize(
    ("kwargs", "message"),
    [
        ({"reward": "dps"}, "unknown reward mode"),
        ({"eval_interval_steps": 1_025}, "multiple of"),
        ({"max_steps": 2_010}, "max_steps .2010. must be a multiple of"),
        ({"epsilon_end": 1.5}, r"\[0, 1\]"),
        ({"learning_starts": 8}, "at least the batch size"),
        ({"batch_size": 0}, "batch_size must be at least 1"),
        ({"rho_step": 0.0}, "rho_step must be positive"),
        ({"replay_dtype": "int8"}, "replay dtype"),
        ({"device": "warp-drive"}, "unknown torch device"),
    ],
)
def test_bad_settings_are_clear_errors(kwargs, message):
    with pytest.raises(RLearningError, match=message):
        RLearningConfig(**kwargs)


def test_defaults_follow_the_paper_and_epsilon_decays_linearly():
    config = RLearningConfig()
    assert (
        config.rho_step,
        config.decisions_per_reset,
        config.eval_interval_steps,
        config.patience,
        config.reward,
        config.threads,
    ) == (1e-4, 50, 20_000, 10, "telescoping", 2)
    assert config.epsilon(0) == 1.0 and config.epsilon(10**9) == 0.1
    assert config.epsilon(25_000) == pytest.approx(0.55)


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_dps_max_agent_only_chooses_valid_goals(seed):
    world = make_gridworld("periodic", 1, 0)
    agent = DpsMaxAgent(QNet(world.grid_shape, 3, seeds=(seed,)))
    obs, info = world.reset(seed=seed)
    agent.reset(obs, info)
    for _ in range(5):
        action = agent.act(obs, info)
        assert info["action_mask"][action]
        obs, reward, _, _, info = world.step(action)
        agent.observe(action, reward, obs, info)


def test_progress_prints_plain_lines_when_not_a_terminal_and_a_bar_on_one():
    stats = ProgressStats(
        steps=40_000,
        steps_per_s=312.4,
        training=1,
        last_dps=(0.0712,),
        rho=(0.0654,),
        evaluated=True,
    )
    assert format_stats(stats) == "step 40,000 | 312 steps/s | DPS 0.0712 | rho 0.0654"
    plain = io.StringIO()
    progress = ConsoleProgress(plain)
    progress.report(stats)
    progress.report(ProgressStats(40_500, 300.0, 1, (0.0712,), (0.0655,), evaluated=False))
    progress.close()
    assert plain.getvalue() == format_stats(stats) + "\n"

    class Terminal(io.StringIO):
        def isatty(self) -> bool:
            return True

    terminal = Terminal()
    bar = ConsoleProgress(terminal, total_steps=100_000)
    bar.report(stats)
    bar.close()
    assert "40000/100000" in terminal.getvalue() and "DPS 0.0712" in terminal.getvalue()


# -- training --------------------------------------------------------------------------------------


def _tiny_config(tmp_path, **overrides) -> RLearningConfig:
    map_path = tmp_path / "tiny.txt"
    map_path.write_text(TINY_MAP)
    world = GridWorldSpec(
        events="periodic",
        bound=1,
        instance=1,
        map_path=str(map_path),
        n_locations=1,
        period_range_s=(10, 10),
    )
    settings_ = dict(
        world=world,
        buffer_size=5_000,
        learning_starts=200,
        eval_interval_steps=250,
        eval_duration_s=500.0,
        patience=4,
        max_steps=1_000,
        epsilon_decay_steps=1_000,
        learning_rate=1e-3,
        target_sync_steps=100,
        threads=1,  # a core busy elsewhere stalls every two-thread operation
    )
    settings_.update(overrides)
    return RLearningConfig(**settings_)


@pytest.mark.parametrize("mode", ["telescoping", "smdp-rate"])
def test_training_on_a_tiny_map_learns_to_go_to_its_one_periodic_event(tmp_path, mode):
    config = _tiny_config(
        tmp_path, reward=mode, max_steps=750, rho_step=1e-4 if mode == "telescoping" else 1e-2
    )
    threads = torch.get_num_threads()
    result = train(config, tmp_path / "policy.pt", command="pytest")
    assert torch.get_num_threads() == threads
    world = config.world.make()
    assert len(world.locations) == 1  # one event every 10 s: DPS 0.1 by waiting on its cell
    learned = DpsMaxAgent.from_policy(world, load_policy(result.policy_path))
    untrained = DpsMaxAgent(QNet(world.grid_shape, 3, seeds=(config.seed,)))
    dps = [evaluate(world, learned, seed=100 + i, steps_s=600).dps for i in range(3)]
    before = [evaluate(world, untrained, seed=100 + i, steps_s=600).dps for i in range(3)]
    assert min(dps) >= 0.08 > 0.01 >= max(before)
    assert result.best_dps >= 0.08 and result.policy_path.exists()
    assert not (tmp_path / "policy.pt.resume").exists()
    meta = load_policy(result.policy_path).metadata
    assert (meta.reward_mode, meta.training_steps, meta.command) == (
        mode,
        result.best_step,
        "pytest",
    )
    assert meta.eval_dps == result.best_dps
    assert meta.finished and meta.history == {
        "evaluations": [[e.step, e.dps, e.rho] for e in result.evaluations],
        "steps": result.steps,
        "stopped_early": result.stopped_early,
    }


def test_a_killed_run_resumes_and_ends_bit_for_bit_like_an_unbroken_run(tmp_path):
    config = _tiny_config(
        tmp_path,
        eval_interval_steps=100,
        learning_starts=50,
        max_steps=300,
        patience=10,
        target_sync_steps=30,
    )
    whole = train(config, tmp_path / "whole.pt")
    with pytest.raises(KeyboardInterrupt):
        train(config, tmp_path / "broken.pt", progress=KillAfter(2))
    assert (tmp_path / "broken.pt.resume").exists()
    resumed = train(config, tmp_path / "broken.pt")
    assert resumed.resumed_from_step == 200 and whole.resumed_from_step is None
    assert resumed.evaluations == whole.evaluations and resumed.steps == whole.steps == 300
    assert torch.equal(
        load_policy(tmp_path / "broken.pt").params, load_policy(tmp_path / "whole.pt").params
    )
    with pytest.raises(KeyboardInterrupt):
        train(config, tmp_path / "again.pt", progress=KillAfter(1))
    with pytest.raises(RLearningError, match="another training command"):
        train(dataclasses.replace(config, seed=9), tmp_path / "again.pt")


def test_max_steps_is_the_cap_even_below_an_evaluation_interval(tmp_path):
    config = _tiny_config(tmp_path, eval_interval_steps=500, max_steps=300, patience=10)
    result = train(config, tmp_path / "capped.pt")
    assert result.steps == 300 and [e.step for e in result.evaluations] == [300]
    longer = train(dataclasses.replace(config, max_steps=700), tmp_path / "longer.pt")
    assert [e.step for e in longer.evaluations] == [500, 700] and longer.steps == 700


def test_a_diverged_training_stops_at_the_next_report_and_never_marks_its_policy_finished(
    tmp_path,
):
    config = _tiny_config(tmp_path, learning_rate=1e9, eval_interval_steps=250, max_steps=1_000)
    policy = tmp_path / "diverged.pt"
    with pytest.raises(RLearningError, match="diverged by step") as raised:
        train(config, policy)
    step = int(re.search(r"step ([\d,]+)", str(raised.value)).group(1).replace(",", ""))
    assert config.learning_starts < step < config.max_steps
    assert step % config.report_every_steps == 0 or step % config.eval_interval_steps == 0
    if policy.exists():  # an evaluation before the divergence kept finite weights
        kept = load_policy(policy)
        assert not kept.metadata.finished and bool(torch.isfinite(kept.params).all())


def test_evaluations_from_the_same_starts_differ_by_the_weights_alone(tmp_path):
    from csweep_mj.agents.trainer import _EVAL_STREAM, _derive_seed

    settings_ = dict(max_steps=750, rho_step=1e-4)
    for same in (False, True):
        config = _tiny_config(tmp_path, eval_same_starts=same, **settings_)
        result = train(config, tmp_path / f"{same}.pt")
        index = [e.step for e in result.evaluations].index(result.best_step)
        seed = _derive_seed(config.seed, _EVAL_STREAM, 0 if same else index)
        world = config.world.make_eval_worlds()[0]
        kept = DpsMaxAgent.from_policy(world, load_policy(result.policy_path))
        assert index > 0 and result.best_dps > 0
        assert evaluate(world, kept, seed=seed, steps_s=config.eval_duration_s).dps == (
            result.best_dps
        )


class _Wrapped:
    """A gridworld behind the world interface only (not a ``GridWorld``), as the house is."""

    world_kind = "wrapped-grid"

    def __init__(self, inner) -> None:
        self.inner = inner
        self.map_sha256 = inner.grid_map.sha256
        self.alpha_per_s = inner.config.alpha_per_s

    def __getattr__(self, name):
        return getattr(self.inner, name)


@dataclasses.dataclass(frozen=True)
class _WrappedSpec:
    """A world factory of wrapped gridworlds."""

    grid: GridWorldSpec

    def make(self) -> _Wrapped:
        return _Wrapped(self.grid.make())

    def make_eval_worlds(self) -> list[_Wrapped]:
        return [self.make()]

    def details(self, world: _Wrapped) -> dict:
        return {"wrapped": self.grid.details(world.inner)}


def test_the_trainer_trains_in_any_world_its_factory_makes(tmp_path):
    config = _tiny_config(tmp_path, eval_interval_steps=100, learning_starts=50, max_steps=200)
    wrapped = dataclasses.replace(config, world=_WrappedSpec(config.world))
    grid = train(config, tmp_path / "grid.pt")
    other = train(wrapped, tmp_path / "wrapped.pt")
    assert grid.evaluations == other.evaluations
    policy = load_policy(other.policy_path)
    assert torch.equal(policy.params, load_policy(grid.policy_path).params)
    assert policy.metadata.world.world_kind == "wrapped-grid"
    details = {"wrapped": config.world.details(config.world.make())}
    assert policy.metadata.world_details == json.loads(json.dumps(details))


@pytest.mark.kernels
def test_training_gives_the_same_weights_for_any_thread_count(tmp_path):
    config = _tiny_config(tmp_path, eval_interval_steps=100, learning_starts=50, max_steps=200)
    one = train(config, tmp_path / "one.pt")
    two = train(dataclasses.replace(config, threads=2), tmp_path / "two.pt")
    assert one.evaluations == two.evaluations
    assert torch.equal(load_policy(one.policy_path).params, load_policy(two.policy_path).params)


def test_group_drops_a_finished_instance_and_keeps_the_others_state(tmp_path):
    configs = [_tiny_config(tmp_path, seed=s, learning_starts=50, max_steps=200) for s in (1, 2, 3)]
    trainer = GroupTrainer(configs, [tmp_path / f"p{s}.pt" for s in (1, 2, 3)])
    trainer.train_steps(80)
    params, target = trainer.net.params.detach().clone(), trainer.target.clone()
    moments = trainer.optimizer.state[trainer.net.params]["exp_avg"].clone()
    rho = trainer.rho.clone()
    trainer.members[1].finished = True
    trainer._drop_finished()
    assert [m.config.seed for m in trainer.members] == [1, 3]
    assert torch.equal(trainer.net.params.detach(), params[[0, 2]])
    assert torch.equal(trainer.target, target[[0, 2]]) and torch.equal(trainer.rho, rho[[0, 2]])
    assert torch.equal(trainer.optimizer.state[trainer.net.params]["exp_avg"], moments[[0, 2]])
    trainer.train_steps(1)


def test_instances_trained_together_may_differ_only_in_world_and_seed(tmp_path):
    a = _tiny_config(tmp_path)
    with pytest.raises(RLearningError, match="differ only"):
        GroupTrainer(
            [a, _tiny_config(tmp_path, learning_rate=1e-2)], [tmp_path / "a", tmp_path / "b"]
        )
    with pytest.raises(RLearningError, match="own policy path"):
        GroupTrainer([a, a], [tmp_path / "a", tmp_path / "a"])
    results = GroupTrainer(
        [_tiny_config(tmp_path, seed=s, max_steps=250) for s in (0, 1)],
        [tmp_path / "g0.pt", tmp_path / "g1.pt"],
    ).run()
    assert [r.steps for r in results] == [250, 250]
    assert all(r.policy_path.exists() for r in results)


# The compiled backend's passes overlap on its second thread; torch's convolutions overlap
# nothing (they run before ``meanwhile``), and two intra-op threads beside another busy process
# make them about five times slower.
@pytest.mark.parametrize("backend, threads", [("im2col", 2), ("conv", 1)])
def test_overlap_on_and_off_train_to_the_same_bits(tmp_path, backend, threads):
    configs = [
        _tiny_config(tmp_path, seed=s, learning_starts=50, target_sync_steps=40, backend=backend)
        for s in (1, 2, 3)
    ]
    trainers = []
    for overlap in (True, False):
        trainer = GroupTrainer(
            [dataclasses.replace(c, overlap=overlap, threads=threads) for c in configs],
            [tmp_path / f"overlap{overlap}_{s}.pt" for s in (1, 2, 3)],
        )
        with trainer.cpu_threads():
            trainer.train_steps(170)  # two calls: the second starts its first step afresh
            trainer.train_steps(130)
        trainers.append(trainer)
    on, off = trainers
    assert on.step == off.step == 300
    assert torch.equal(on.net.params, off.net.params)
    assert torch.equal(on.target, off.target) and not torch.equal(on.target, on.net.params)
    assert torch.equal(on.rho, off.rho) and bool((on.rho != 0).all())
    adam = [t.optimizer.state[t.net.params] for t in trainers]
    assert float(adam[0]["step"]) == 300 - 50  # updates from step 51, the 50 stored before it
    for name in ("step", "exp_avg", "exp_avg_sq"):
        assert torch.equal(adam[0][name], adam[1][name])
    for a, b in zip(on.instances, off.instances, strict=True):
        replay = [a.buffer.state_dict(), b.buffer.state_dict()]
        assert replay[0].keys() == replay[1].keys()
        assert all(torch.equal(replay[0][k], replay[1][k]) for k in replay[0])
        assert a.rng.bit_generator.state == b.rng.bit_generator.state
