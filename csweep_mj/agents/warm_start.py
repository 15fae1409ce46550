"""A training that starts from a trained policy's weights (beyond the paper).

``RLearningConfig.init_policy`` names a policy file; the trainer's network then starts from its
weights and its rho instead of from seeded ones. The policy must fit the training's world but
for observation channels the world adds after the policy's own (a team's channel of the other
robots, ``team_channel``): the first layer's weights on those channels start at zero, so the
network starts out as the policy itself (it ignores what it has not learned to read), and
training teaches it what the new channels say. So a team is trained from the single-robot
policy instead of from nothing.
"""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch
from torch import Tensor

from csweep_mj.agents.checkpoint import (
    CheckpointError,
    CheckpointMismatchError,
    check_fits,
    load_policy,
    network_to_dict,
    world_identity,
)
from csweep_mj.agents.errors import RLearningError
from csweep_mj.agents.qnet import ParamLayout


def widened_params(params: Tensor, old: ParamLayout, new: ParamLayout) -> Tensor:
    """(P_new,) ``params`` (P_old,) laid out for ``new``: every weight and bias copied into the
    leading part of its slot, what a slot has beyond the old one's shape set to zero.

    Raises:
        RLearningError: the layouts name other layers, or a slot that shrinks.
    """
    if [s.name for s in old.slots] != [s.name for s in new.slots]:
        raise RLearningError("the policy's network has other layers than the training's")
    out = torch.zeros(new.size, dtype=params.dtype)
    for was, now in zip(old.slots, new.slots, strict=True):
        if len(was.shape) != len(now.shape) or any(
            a > b for a, b in zip(was.shape, now.shape, strict=True)
        ):
            raise RLearningError(f"layer {now.name} is {now.shape}, the policy's {was.shape}")
        block = torch.zeros(now.shape, dtype=params.dtype)
        block[tuple(slice(0, n) for n in was.shape)] = params[
            was.offset : was.offset + math.prod(was.shape)
        ].reshape(was.shape)
        out[now.offset : now.offset + math.prod(now.shape)] = block.reshape(-1)
    return out


def initial_state(policy_path: str | Path, net: Any, world: Any) -> tuple[Tensor, float]:
    """The start of a training from ``policy_path``: (P,) weights laid out for ``net`` and the
    policy's rho.

    Raises:
        RLearningError: an unreadable policy, one for another world (map, grid, cell, alpha), one
            with more channels than ``world`` has, or one of other layers than ``net``'s.
    """
    try:
        policy = load_policy(policy_path)
        have, want = world_identity(world), policy.metadata.world
        if want.channels > have.channels:
            raise RLearningError(
                f"{policy_path}: {want.channels} observation channels, the training's world has "
                f"{have.channels}"
            )
        widened = replace(policy.metadata, world=replace(want, channels=have.channels))
        check_fits(widened, world)
        trained = policy.metadata.world_details.get("house", {})
        for name in ("furniture_channel", "wait_action"):  # the channels' meaning, the actions
            here = getattr(getattr(world, "config", None), name, None)
            if name in trained and here is not None and here != trained[name]:
                raise RLearningError(
                    f"{policy_path}: trained with {name} {trained[name]}, the training has {here}"
                )
        old = policy.network()
    except (CheckpointError, CheckpointMismatchError) as error:
        raise RLearningError(f"--init-policy: {error}") from None
    if network_to_dict(old.config) != network_to_dict(net.config):
        raise RLearningError(f"{policy_path}: its network has other layers than the training's")
    return widened_params(policy.params, old.layout, net.layout), float(policy.metadata.rho)
