"""DPS-max: the greedy policy of a learned Q-network (paper section IV)."""

from __future__ import annotations

from typing import Any

import numpy as np
import torch
from torch import Tensor

from csweep_mj.agents.checkpoint import Policy, check_fits
from csweep_mj.agents.errors import RLearningError
from csweep_mj.agents.qnet import QNet, masked_argmax


class DpsMaxAgent:
    """The learned policy: the free cell with the highest Q-value (the shared agent interface).

    Args:
        net: the Q-network.
        params: (1, P) parameters to use (default: ``net``'s own, which must be one member).

    Raises:
        RLearningError: several members and no ``params`` to pick one.
    """

    name = "dps-max"

    def __init__(self, net: QNet, params: Tensor | None = None) -> None:
        if params is None and net.members != 1:
            raise RLearningError(f"the network has {net.members} members: say which to use")
        self.net = net
        self.params = params if params is not None else net.params.detach()
        self.device = self.params.device

    @classmethod
    def from_policy(cls, world: Any, policy: Policy, device: str = "cpu") -> DpsMaxAgent:
        """The agent of a loaded policy file, for ``world``.

        Raises:
            CheckpointMismatchError: the policy was trained for another world.
        """
        check_fits(policy.metadata, world)
        return cls(policy.network(device))

    def q_values(self, obs: np.ndarray) -> Tensor:
        """(H*W,) Q-values of the observation ``obs`` (C, H, W)."""
        x = torch.as_tensor(obs, dtype=torch.float32, device=self.device)[None, None]
        with torch.no_grad():
            return self.net(x, self.params)[0, 0]

    def reset(self, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Nothing to forget: the policy depends on the observation only."""

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> int:
        """The valid goal cell with the highest Q-value."""
        free = torch.as_tensor(info["action_mask"], dtype=torch.bool, device=self.device)
        return int(masked_argmax(self.q_values(obs), free))

    def observe(self, action: int, reward: float, obs: np.ndarray, info: dict[str, Any]) -> None:
        """Learns nothing (learning happens in ``csweep_mj.agents.trainer.GroupTrainer``)."""
