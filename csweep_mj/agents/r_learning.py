"""Deep R-learning's update rule (paper section IV-C, Algorithm 1, lines 7-15).

Algorithm 1, and where each line lives (numbered as its statements; the typeset algorithm also
numbers its ``end if``, which makes line 15 here its line 16):

1. empty replay buffer ``D`` -- ``replay.ReplayBuffer``;
2. network ``Q`` with random ``theta = theta^-`` -- ``qnet.QNet`` and a copy of its parameters
   (``trainer.GroupTrainer``);
3. ``rho = 0`` -- ``trainer.GroupTrainer``;
4. for t = 1..M -- ``trainer.GroupTrainer``;
5. choose ``a_t`` epsilon-greedily -- ``trainer.GroupTrainer.act``;
6. execute it, store ``(s_t, a_t, r_t, s_t+1)`` in ``D`` -- the same;
7. sample a batch from ``D`` -- ``replay.ReplayBuffer.sample``
   (``trainer.GroupTrainer.begin_step``), handed to the update as a ``replay.TensorBatch``;
8. ``q_max = Q(s_j+1, argmax_a Q(s_j+1, a; theta); theta^-)`` -- ``next_state_values`` (the
   two networks' values) and ``double_q_targets``;
9. ``y_j = r_j - rho + q_max`` -- ``double_q_targets``;
10. a gradient step on ``(y_j - Q(s_j, a_j; theta))^2`` -- ``QNet.td_gradient`` (the
    gradient) and the optimiser's step;
11. ``Delta_j = y_j - Q(s_j, a_j; theta)`` -- the TD errors of line 10's loss;
12. ``Delta`` = mean of ``Delta_j`` over the entries with ``|Q(s_j, a_j) - max_a Q(s_j, a)| <
    delta`` -- ``near_greedy`` (the entries) and ``rho_update``;
13-14. if that set is not empty, ``rho += alpha * Delta`` -- ``rho_update``;
15. every ``tau`` steps ``theta^- = theta`` -- ``sync_target``.

``r_learning_update`` runs lines 8-15 on a drawn batch, in that order, for K members at once.
The trainer's default runs the same pieces with its other work during the network's passes
(``csweep_mj.agents.overlap``), to the same bits.

Line 11's TD errors are those of line 10's loss (``theta`` before the gradient step), as the
paper's "the TD errors of the batch are averaged" reads.

Reward modes (``RLearningConfig.reward``):

* ``telescoping`` (the paper): ``r_j`` is the world's Proposition reward ``n phi_n / t_n -
  (n-1) phi_{n-1} / t_{n-1}``, so rho estimates DPS through the average reward per decision.
* ``smdp-rate`` (beyond the paper, the classical SMDP average-reward target):
  ``y_j = d_j - rho * tau_j + q_max`` with ``d_j`` the step's detections and ``tau_j`` its
  duration in seconds; rho then estimates detections per second directly, and lines 12-14
  become the classical SMDP rule ``rho += alpha * (sum d_j / sum tau_j - rho)`` over the same
  near-greedy entries (see ``rho_update``).

An auxiliary head (``aux_weight``, beyond the paper, for training in a simulator): a network
with a second output map (``unet.UNetConfig.aux_head``) learns, in line 10's pass, to predict
each state's rate map (the world's ``event_rate_map``: where events happen and how often,
which the simulator knows and the policy never sees), ``aux_weight`` times its mean squared
error over the free cells joining the TD loss. Every cell of every state then has a target,
where a TD target reaches one cell. At ``aux_weight = 0`` (the default) the update is
Algorithm 1's.

A conservative penalty (``conservative_weight``, beyond the paper, for training from fixed data):
line 10's loss gains CQL's term (Kumar et al. 2020, CQL(H)), ``w * mean_j (log sum_a exp Q(s_j,
a) - Q(s_j, a_j))`` over the free cells ``a`` of ``s_j`` (``conservative_gradient``). It pushes
down the values of cells the data never chose, whose overestimates line 8's max would otherwise
pick and bootstrap from, and pushes up the data's own actions. At ``w = 0`` (the default) the
update is Algorithm 1's, bit for bit.

Rho rules (``RLearningConfig.rho_rule``), what lines 11-12 average:

* ``td-error`` (Algorithm 1, the telescoping reward's default): the TD errors ``Delta_j``.
* ``observed`` (smdp-rate's rule, and beyond the paper for the telescoping reward): the
  observed outcomes alone, ``Delta = mean_G r_j - rho``, so rho tracks the mean reward of the
  near-greedy transitions (by the telescoping identity, their DPS) with no ``Q`` term. Under
  ``td-error`` the network fits each sync period's targets within a few updates, so the TD
  errors measure that fit and average about 0 (a little below on line 12's entries) whatever
  rho's error; rho stays below the mean reward and drifts down, and the gap raises the common
  level of ``Q`` every period (measured in ``eval/rho_drift.md``).
* ``differential`` (beyond the paper, for training from fixed data, either reward): Differential
  Q-learning's rule (Wan, Naik and Sutton 2021), the TD errors of *every* entry of the batch,
  not only line 12's near-greedy ones: ``Delta = mean_j Delta_j`` (smdp-rate: ``sum_j Delta_j /
  sum_j tau_j``, an error per second). Off-policy data (a route) holds few near-greedy entries,
  so the other rules barely move rho and the common level of ``Q`` climbs by the gap between
  the greedy policy's rate and rho every sync period. Every entry's TD error carries that
  climb, so rho rises until the level stops climbing, the fixed point of Differential
  Q-learning, whose tabular form converges off-policy.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, Protocol

import torch
from torch import Tensor

from csweep_mj.agents.errors import RLearningError
from csweep_mj.agents.qnet import DoubleQTargets, QNet, masked_max
from csweep_mj.agents.replay import TensorBatch
from csweep_mj.agents.unet import AuxiliaryTargets

RewardMode = Literal["telescoping", "smdp-rate"]
REWARD_MODES: tuple[str, ...] = ("telescoping", "smdp-rate")
RHO_RULES: tuple[str, ...] = ("auto", "td-error", "observed", "differential")


class UpdateSettings(Protocol):
    """The settings an update reads (``trainer.RLearningConfig`` holds them)."""

    @property
    def reward(self) -> str:
        """The reward mode, one of ``REWARD_MODES``."""
        ...

    @property
    def delta(self) -> float:
        """Line 12's closeness to greedy, in Q units."""
        ...

    @property
    def rho_rule(self) -> str:
        """What lines 11-12 average, one of ``RHO_RULES`` (see ``resolve_rho_rule``)."""
        ...

    @property
    def rho_step(self) -> float:
        """Line 14's step size alpha."""
        ...

    @property
    def target_sync_steps(self) -> int:
        """Line 15's tau."""
        ...

    @property
    def aux_weight(self) -> float:
        """The auxiliary head's loss weight (beyond the paper; 0: none)."""
        ...


def auxiliary_targets(batch: TensorBatch, config: UpdateSettings) -> AuxiliaryTargets | None:
    """The batch's auxiliary targets for line 10's pass (beyond the paper), or None: the
    states' rate maps, over their free cells, at ``config.aux_weight``."""
    if batch.rate_maps is None or config.aux_weight <= 0:
        return None
    return AuxiliaryTargets(batch.rate_maps, batch.free, config.aux_weight)


def next_state_values(net: QNet, target_params: Tensor, next_obs: Tensor) -> tuple[Tensor, Tensor]:
    """Line 8's two network calls in one pass: ``(Q(s', .; theta), Q(s', .; theta^-))``.

    Args:
        net: the online network (K members).
        target_params: (K, P) target parameters.
        next_obs: (K, B, C, H, W) next states.

    Returns:
        Two (K, B, H*W) tensors, without gradient.
    """
    members = net.members
    with torch.no_grad():
        q = net(next_obs, (net.params, target_params))
    return q[:members], q[members:]


def double_q_targets(
    reward_mode: str,
    rewards: Tensor,
    detections: Tensor,
    durations_s: Tensor,
    rho: Tensor,
    q_next_online: Tensor,
    q_next_target: Tensor,
    next_free: Tensor,
) -> DoubleQTargets:
    """Lines 8-9: the double-DQN R-learning targets ``y_j``.

    ``q_max = Q(s', argmax_a Q(s', a; theta); theta^-)`` with the argmax over the free cells of
    ``s'``; then ``y = r - rho + q_max`` (telescoping) or ``y = d - rho * tau + q_max``
    (smdp-rate). ``evaluate()`` gives their values; a compiled TD pass can finish them itself
    (``QNet.td_gradient``, the same values).

    Args:
        reward_mode: "telescoping" or "smdp-rate".
        rewards, detections, durations_s: (K, B) step outcomes.
        rho: (K,) average-reward estimates.
        q_next_online: (K, B, H*W) ``Q(s', .; theta)``.
        q_next_target: (K, B, H*W) ``Q(s', .; theta^-)``.
        next_free: (K, B, H*W) bool free cells of ``s'``.
    """
    if reward_mode == "telescoping":
        offset = rewards - rho[:, None]
    elif reward_mode == "smdp-rate":
        offset = detections - rho[:, None] * durations_s
    else:
        raise RLearningError(f"unknown reward mode {reward_mode!r}")
    return DoubleQTargets(offset, q_next_online, q_next_target, next_free)


def near_greedy(q: Tensor, actions: Tensor, free: Tensor, delta: float) -> Tensor:
    """Line 12's entries: ``|Q(s_j, a_j) - max_a Q(s_j, a)| < delta``, the max over free cells.

    Args:
        q: (K, B, H*W) ``Q(s_j, .; theta)``.
        actions: (K, B) int64 actions ``a_j``.
        free: (K, B, H*W) bool cells that were valid actions in ``s_j``.
        delta: the closeness to greedy.

    Returns:
        (K, B) bool.
    """
    q_taken = q.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
    return (q_taken - masked_max(q, free)).abs() < delta


def resolve_rho_rule(reward_mode: str, rho_rule: str) -> str:
    """The rho rule a reward mode runs: ``auto`` is ``td-error`` for telescoping (Algorithm 1)
    and ``observed`` for smdp-rate, whose rule is always the observed rate.

    Raises:
        RLearningError: an unknown rule, or ``td-error`` with smdp-rate.
    """
    if rho_rule not in RHO_RULES:
        raise RLearningError(f"unknown rho rule {rho_rule!r} (choose {', '.join(RHO_RULES)})")
    if reward_mode == "smdp-rate":
        if rho_rule == "td-error":
            raise RLearningError(
                "the smdp-rate reward's rho follows the observed rate (or, beyond the paper, "
                "the differential rule)"
            )
        return "differential" if rho_rule == "differential" else "observed"
    return "td-error" if rho_rule == "auto" else rho_rule


def rho_update(
    reward_mode: str,
    rho_rule: str,
    rho: Tensor,
    td_errors: Tensor,
    near_greedy: Tensor,
    rewards: Tensor,
    detections: Tensor,
    durations_s: Tensor,
    rho_step: float,
) -> tuple[Tensor, Tensor]:
    """Lines 12-14: move rho by the average error of the near-greedy entries ``G``.

    The ``differential`` rule (beyond the paper) takes ``G`` to be the whole batch and averages
    its TD errors (smdp-rate: ``sum_j Delta_j / sum_j tau_j``).

    telescoping, ``td-error`` (Algorithm 1): ``Delta = mean_{j in G} Delta_j``, the mean TD
    error. telescoping, ``observed``: ``Delta = mean_G r_j - rho``. smdp-rate (always
    ``observed``): ``Delta = sum_G (d_j - rho * tau_j) / sum_G tau_j = sum_G d_j / sum_G tau_j -
    rho``, the classical SMDP rule that moves rho towards the detection rate of the
    near-greedy transitions (the TD error without its ``Q`` terms, whose maximisation bias
    at greedy actions would drag rho down).

    In all, ``rho += rho_step * Delta`` where ``G`` is not empty; rho is unchanged elsewhere.

    Args:
        reward_mode: "telescoping" or "smdp-rate".
        rho_rule: one of ``RHO_RULES`` (``resolve_rho_rule``).
        rho: (K,) current estimates.
        td_errors: (K, B) ``Delta_j``.
        near_greedy: (K, B) bool, ``|Q(s_j, a_j) - max_a Q(s_j, a)| < delta``.
        rewards: (K, B) telescoping rewards ``r_j``.
        detections: (K, B) detections ``d_j``.
        durations_s: (K, B) step durations ``tau_j``.
        rho_step: the step size alpha.

    Returns:
        ``(new rho (K,), entries used (K,) int64)``.
    """
    rule = resolve_rho_rule(reward_mode, rho_rule)
    entries = torch.ones_like(near_greedy) if rule == "differential" else near_greedy
    weight = entries.to(td_errors.dtype)
    used = entries.sum(dim=1)
    if reward_mode == "telescoping":
        denominator = weight.sum(dim=1)
    elif reward_mode == "smdp-rate":
        denominator = (durations_s * weight).sum(dim=1)
    else:
        raise RLearningError(f"unknown reward mode {reward_mode!r}")
    if rule == "observed":
        outcomes = rewards if reward_mode == "telescoping" else detections
        total = (outcomes * weight).sum(dim=1) - rho * denominator
    else:  # td-error (telescoping only) or differential
        total = (td_errors * weight).sum(dim=1)
    defined = denominator > 0
    mean = total / torch.where(defined, denominator, torch.ones_like(denominator))
    return torch.where(defined, rho + rho_step * mean, rho), used


def conservative_gradient(
    net: QNet, obs: Tensor, actions: Tensor, free: Tensor, weight: float
) -> Tensor:
    """The gradient of CQL's penalty ``w * mean_j (logsumexp_{a free} Q(s_j, a) - Q(s_j, a_j))``.

    Beyond the paper (see the module docstring): summed over the members, as line 10's loss.

    Args:
        net: the online network (K members).
        obs: (K, B, C, H, W) states ``s_j``.
        actions: (K, B) int64 actions ``a_j``.
        free: (K, B, H*W) bool cells that were valid actions in ``s_j``.
        weight: the penalty's weight ``w``.

    Returns:
        The (K, P) gradient with respect to ``net.params``.
    """
    with torch.enable_grad():
        q = net(obs)
        spread = torch.logsumexp(q.masked_fill(~free, -torch.inf), dim=-1)
        taken = q.gather(-1, actions.unsqueeze(-1)).squeeze(-1)
        penalty = weight * (spread - taken).mean(dim=1).sum()
        (grad,) = torch.autograd.grad(penalty, net.params)
    return grad


def sync_target(net: QNet, target_params: Tensor, step: int, target_sync_steps: int) -> None:
    """Line 15: ``theta^- = theta`` when ``step`` is a multiple of tau (``target_sync_steps``)."""
    if step % target_sync_steps == 0:
        with torch.no_grad():
            target_params.copy_(net.params)


@dataclass(frozen=True)
class UpdateResult:
    """What one update did, per member.

    Attributes:
        loss: (K,) mean squared TD error of the batch (before the step).
        rho: (K,) rho after the update.
        td_errors: (K, B) ``Delta_j = y_j - Q(s_j, a_j; theta)``.
        near_greedy: (K, B) bool entries that moved rho.
    """

    loss: Tensor
    rho: Tensor
    td_errors: Tensor
    near_greedy: Tensor


def r_learning_update(
    net: QNet,
    target_params: Tensor,
    optimizer: torch.optim.Optimizer,
    batch: TensorBatch,
    rho: Tensor,
    step: int,
    config: UpdateSettings,
    conservative_weight: float = 0.0,
) -> UpdateResult:
    """Lines 8-15 of Algorithm 1 on line 7's batch, for every member at once.

    Args:
        net: the online network (its parameters take one optimiser step).
        target_params: (K, P) target parameters (overwritten by theta when ``step`` is a
            multiple of ``config.target_sync_steps``).
        optimizer: the optimiser of ``net.params``.
        batch: the drawn transitions (line 7).
        rho: (K,) current average-reward estimates (not modified).
        step: the training step t (1-based) this update belongs to.
        config: reward mode, delta, rho step size and tau.
        conservative_weight: the weight of CQL's penalty in line 10's loss (beyond the paper;
            0: none, Algorithm 1's update).

    Returns:
        Loss, new rho, TD errors and the near-greedy entries.
    """
    # Line 8: q_max = Q(s_j+1, argmax_a Q(s_j+1, a; theta); theta^-), from both networks' values
    # of s_j+1 (double_q_targets takes the argmax over the free cells and its target value).
    q_next_online, q_next_target = next_state_values(net, target_params, batch.next_obs)
    # Line 9: y_j = r_j - rho + q_max (smdp-rate: d_j - rho * tau_j + q_max).
    targets = double_q_targets(
        config.reward,
        batch.rewards,
        batch.detections,
        batch.durations_s,
        rho,
        q_next_online,
        q_next_target,
        batch.next_free,
    ).evaluate()
    # Line 10: a gradient descent step on (y_j - Q(s_j, a_j; theta))^2, the batch's mean, summed
    # over the members.
    q, td_errors, grad = net.td_gradient(
        batch.obs, batch.actions, targets, auxiliary=auxiliary_targets(batch, config)
    )
    if conservative_weight > 0:  # beyond the paper: CQL's penalty joins line 10's loss
        grad = grad + conservative_gradient(
            net, batch.obs, batch.actions, batch.free, conservative_weight
        )
    net.params.grad = grad
    optimizer.step()
    # Line 11: Delta_j = y_j - Q(s_j, a_j; theta), line 10's TD errors (theta before its step).
    # Line 12: Delta = avg{Delta_j : |Q(s_j, a_j) - max_a Q(s_j, a)| < delta}; the entries:
    greedy = near_greedy(q, batch.actions, batch.free, config.delta)
    # Lines 12-14: Delta over those entries and, if it is well-defined, rho += alpha * Delta.
    new_rho, _ = rho_update(
        config.reward,
        config.rho_rule,
        rho,
        td_errors,
        greedy,
        batch.rewards,
        batch.detections,
        batch.durations_s,
        config.rho_step,
    )
    # Line 15: every tau steps, theta^- = theta.
    sync_target(net, target_params, step, config.target_sync_steps)
    return UpdateResult(
        loss=td_errors.square().mean(dim=1), rho=new_rho, td_errors=td_errors, near_greedy=greedy
    )
