"""Overlap: the trainer's network passes run while its other work runs, to the same bits.

An execution layer over the update rule (``csweep_mj.agents.r_learning``), switched by
``RLearningConfig.overlap``: off, the trainer runs ``r_learning_update`` one thing at a time,
with the same results bit for bit.

A network pass of the compiled backend starts on its threads but the calling one, which does
other work first and then joins them (``meanwhile`` of ``QNet.forward`` and
``QNet.td_gradient``). Each training step runs two passes:

* the TD pass (the targets of lines 8-9, ``DoubleQTargets``; line 10's forward and backward;
  the Adam step itself, ``compiled_adam_step``) while the greedy actions are picked, the worlds
  step (lines 5-6) and the next step's batch is drawn (line 7): ``r_learning_gradient``;
* then one pass of the online and the target network on the next step's inputs (its line 5
  and line 8 values, with the parameters just stepped, ``step_values``) while rho and tau are
  updated (``r_learning_step``), where the TD pass took the optimiser's step and the step does
  not sync the target network; elsewhere that pass runs at the start of the next step.

That second pass evaluates line 5's current states and line 8's next states in one call, which
saves one network call per step (it is why the trainer draws step t's batch just before it
stores ``(s_t, a_t, ...)``). The compiled backend's values of a sample do not depend on the
other samples of its pass; on the conv backend, whose torch convolutions may choose another
algorithm for another batch, the two are evaluated apart, as the plain path does.

The order of every random draw and the arithmetic are those of one thing at a time, so the
results are the same bit for bit.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import torch
from torch import Tensor

from csweep_mj.agents.qnet import AdamStep, QNet
from csweep_mj.agents.r_learning import (
    UpdateResult,
    UpdateSettings,
    auxiliary_targets,
    double_q_targets,
    near_greedy,
    next_state_values,
    rho_update,
    sync_target,
)
from csweep_mj.agents.replay import TensorBatch


@dataclass(frozen=True)
class TdGradient:
    """Lines 8-10 up to the gradient, per member.

    Attributes:
        q: (K, B, H*W) ``Q(s_j, .; theta)``.
        td_errors: (K, B) ``Delta_j = y_j - Q(s_j, a_j; theta)``.
        grad: (K, P) gradient of the summed members' mean squared TD errors.
        stepped: the optimiser's step was taken in the network's pass already.
    """

    q: Tensor
    td_errors: Tensor
    grad: Tensor
    stepped: bool = False


def compiled_adam_step(net: QNet, optimizer: torch.optim.Optimizer) -> AdamStep | None:
    """The optimiser's next step for the network's compiled TD pass to take, or None.

    Where ``optimizer`` is ``torch.optim.Adam`` on ``net.params`` alone, without weight decay,
    amsgrad or maximize, and ``net`` runs its im2col backend, the step is counted and its
    moments created (torch's own initial state) here, and the pass takes it with torch's
    rounding (``AdamStep``). Elsewhere torch's ``optimizer.step()`` takes it.
    """
    if not isinstance(optimizer, torch.optim.Adam) or len(optimizer.param_groups) != 1:
        return None
    group = optimizer.param_groups[0]
    plain = (
        not group["weight_decay"]
        and not group["amsgrad"]
        and not group["maximize"]
        and isinstance(group["lr"], float)
        and len(group["params"]) == 1
        and group["params"][0] is net.params
    )
    if not plain or net.backend_for(net.params.device) != "im2col":
        return None
    state = optimizer.state[net.params]
    if not state:
        state["step"] = torch.tensor(0.0)
        state["exp_avg"] = torch.zeros_like(net.params, memory_format=torch.preserve_format)
        state["exp_avg_sq"] = torch.zeros_like(net.params, memory_format=torch.preserve_format)
    state["step"] += 1
    beta1, beta2 = group["betas"]
    return AdamStep(
        exp_avg=state["exp_avg"],
        exp_avg_sq=state["exp_avg_sq"],
        lr=group["lr"],
        beta1=float(beta1),
        beta2=float(beta2),
        eps=float(group["eps"]),
        t=int(state["step"]),
    )


def r_learning_gradient(
    net: QNet,
    batch: TensorBatch,
    q_next_online: Tensor,
    q_next_target: Tensor,
    rho: Tensor,
    config: UpdateSettings,
    meanwhile: Callable[[], None] | None = None,
    optimizer: torch.optim.Optimizer | None = None,
) -> TdGradient:
    """Lines 8-10 of Algorithm 1 up to the gradient, in one TD pass for every member.

    Args:
        net: the online network.
        batch: the drawn transitions (line 7).
        q_next_online: (K, B, H*W) ``Q(s', .; theta)``, see ``step_values``.
        q_next_target: (K, B, H*W) ``Q(s', .; theta^-)``.
        rho: (K,) current average-reward estimates.
        config: reward mode.
        meanwhile: work independent of the network (the next decisions' world steps) to run
            while the network's pass runs (``QNet.td_gradient``), or None.
        optimizer: the optimiser of ``net.params``, to step in the network's pass where it
            can (``compiled_adam_step``; ``r_learning_step`` then leaves it), or None.
    """
    # Lines 8-9, finished in the pass.
    targets = double_q_targets(
        config.reward,
        batch.rewards,
        batch.detections,
        batch.durations_s,
        rho,
        q_next_online,
        q_next_target,
        batch.next_free,
    )
    adam = None if optimizer is None else compiled_adam_step(net, optimizer)
    q, td, grad = net.td_gradient(
        batch.obs, batch.actions, targets, meanwhile, adam, auxiliary_targets(batch, config)
    )
    return TdGradient(q=q, td_errors=td, grad=grad, stepped=adam is not None)


def r_learning_step(
    net: QNet,
    target_params: Tensor,
    optimizer: torch.optim.Optimizer,
    batch: TensorBatch,
    gradient: TdGradient,
    rho: Tensor,
    step: int,
    config: UpdateSettings,
) -> UpdateResult:
    """Lines 10-15 of Algorithm 1 from the TD pass's gradient (``r_learning_update``'s pieces).

    Args:
        net: the online network (its parameters take one optimiser step, unless the TD pass
            took it).
        target_params: (K, P) target parameters (overwritten by theta when ``step`` is a
            multiple of ``config.target_sync_steps``).
        optimizer: the optimiser of ``net.params``.
        batch: the drawn transitions (line 7).
        gradient: ``r_learning_gradient`` of the batch.
        rho: (K,) current average-reward estimates (not modified).
        step: the training step t (1-based) this update belongs to.
        config: reward mode, delta, rho step size and tau.

    Returns:
        Loss, new rho, TD errors and the near-greedy entries.
    """
    q, td = gradient.q, gradient.td_errors
    # Line 10's step, where the TD pass did not take it.
    net.params.grad = gradient.grad
    if not gradient.stepped:
        optimizer.step()
    # Lines 11-14.
    greedy = near_greedy(q, batch.actions, batch.free, config.delta)
    new_rho, _ = rho_update(
        config.reward,
        config.rho_rule,
        rho,
        td,
        greedy,
        batch.rewards,
        batch.detections,
        batch.durations_s,
        config.rho_step,
    )
    # Line 15.
    sync_target(net, target_params, step, config.target_sync_steps)
    return UpdateResult(loss=td.square().mean(dim=1), rho=new_rho, td_errors=td, near_greedy=greedy)


@dataclass(frozen=True)
class StepValues:
    """A training step's network values.

    Attributes:
        now: (K, H*W) ``Q(s_t, .; theta)`` of the members' current states (line 5).
        next_online: (K, B, H*W) ``Q(s_j+1, .; theta)`` of the batch's next states (line 8).
        next_target: (K, B, H*W) ``Q(s_j+1, .; theta^-)``.
    """

    now: Tensor
    next_online: Tensor
    next_target: Tensor


def step_values(
    net: QNet,
    target_params: Tensor,
    inputs: Tensor,
    meanwhile: Callable[[], None] | None = None,
) -> StepValues:
    """Line 5's and line 8's values of a step: one pass where the backend allows it.

    Args:
        net: the online network (K members).
        target_params: (K, P) target parameters.
        inputs: (K, 1 + B, C, H, W) the current states, then the batch's next states.
        meanwhile: work to run while the pass runs (``QNet.forward``), or None.
    """
    members = net.members
    if net.backend_for(inputs.device) == "im2col":
        # A sample's values do not depend on the other samples of its pass here.
        with torch.no_grad():
            q = net(inputs, (net.params, target_params), meanwhile)
        return StepValues(q[:members, 0], q[:members, 1:], q[members:, 1:])
    # The plain path's two calls, for its bits (torch may convolve a batch of another size
    # by another algorithm).
    with torch.no_grad():
        now = net(inputs[:, :1])[:, 0]
    next_online, next_target = next_state_values(net, target_params, inputs[:, 1:])
    if meanwhile is not None:
        meanwhile()
    return StepValues(now, next_online, next_target)


class StepStart(Protocol):
    """The start of a training step (``trainer.StepStart``)."""

    @property
    def free_now(self) -> Tensor:
        """(K, H*W) bool free cells of the members' current states."""
        ...

    @property
    def inputs(self) -> Tensor:
        """(K, 1 + B, C, H, W) the current states, then the batch's next states; (K, 1, ...)
        before learning starts."""
        ...

    @property
    def batch(self) -> TensorBatch | None:
        """Line 7's transitions, or None before learning starts."""
        ...


class Trainer(Protocol):
    """What ``overlapped_steps`` drives (``trainer.GroupTrainer``)."""

    config: UpdateSettings
    net: QNet
    target: Tensor
    optimizer: torch.optim.Optimizer
    rho: Tensor
    step: int

    def begin_step(self) -> StepStart:
        """A step's start: new runs where due, then line 7's batch once learning."""
        ...

    def act(self, q_now: Tensor, free_now: Tensor) -> None:
        """Lines 5-6 of the next step for every member (it counts the step)."""
        ...


def overlapped_steps(trainer: Trainer, n_steps: int) -> None:
    """``n_steps`` training steps of every member, scheduled as the module docstring says.

    Each step's successor is started during its TD pass (after its world steps, in the order
    of one thing at a time), so nothing is left started between calls.
    """
    start = trainer.begin_step()
    values: StepValues | None = None
    for remaining in range(n_steps - 1, -1, -1):
        following = _overlapped_step(trainer, start, values, start_next=remaining > 0)
        if following is None:
            return
        start, values = following


def _overlapped_step(
    trainer: Trainer, start: StepStart, values: StepValues | None, start_next: bool
) -> tuple[StepStart, StepValues | None] | None:
    """One training step from its start (and its values, where computed already).

    Returns:
        The next step's start and, where computed in this step, its values; None unless
        ``start_next``.
    """
    net, batch = trainer.net, start.batch
    if batch is None:
        with torch.no_grad():
            q_now = net(start.inputs)[:, 0]
        trainer.act(q_now, start.free_now)
        return (trainer.begin_step(), None) if start_next else None
    if values is None:
        values = step_values(net, trainer.target, start.inputs)
    q_now = values.now
    following: list[StepStart] = []

    def act() -> None:
        # Lines 5-6 of every member, then the next step's start: neither uses the network.
        trainer.act(q_now, start.free_now)
        if start_next:
            following.append(trainer.begin_step())

    gradient = r_learning_gradient(
        net,
        batch,
        values.next_online,
        values.next_target,
        trainer.rho,
        trainer.config,
        meanwhile=act,
        optimizer=trainer.optimizer,
    )
    results: list[UpdateResult] = []

    def step_parameters() -> None:
        results.append(
            r_learning_step(
                net,
                trainer.target,
                trainer.optimizer,
                batch,
                gradient,
                trainer.rho,
                trainer.step,
                trainer.config,
            )
        )

    # The next step's values need theta after this step (taken in the TD pass where it could
    # be) and theta^- after this step's sync.
    syncs = trainer.step % trainer.config.target_sync_steps == 0
    next_values = None
    if following and following[0].batch is not None and gradient.stepped and not syncs:
        next_values = step_values(net, trainer.target, following[0].inputs, step_parameters)
    else:
        step_parameters()
    trainer.rho = results[0].rho
    return (following[0], next_values) if following else None
