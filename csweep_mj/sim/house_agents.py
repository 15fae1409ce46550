"""Agents by name for the house: the baselines on the coarse decision grid, DPS-max on the full."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

from csweep_mj.agents import BASELINES, Agent, make_agent
from csweep_mj.agents.checkpoint import load_policy
from csweep_mj.agents.person_follower import PersonFollowerAgent
from csweep_mj.agents.team import TEAM_AGENTS
from csweep_mj.sim.decision_grid import CoarseAgent
from csweep_mj.sim.house_env import FURNITURE_CHANNEL, HouseWorld


@dataclass(frozen=True)
class PolicyHouse:
    """The house settings a house policy was trained with, that the house must keep for it.

    Attributes:
        resolution_m: the costmap's cell.
        furniture_channel: the fourth observation channel (beyond the paper).
        wait_action: whether the robot's own cell was a goal (``HouseConfig.wait_action``).
    """

    resolution_m: float
    furniture_channel: bool
    wait_action: bool

    @classmethod
    def of(cls, policy: Path | str) -> PolicyHouse:
        """The settings of the policy file ``policy`` (``CheckpointError`` when unreadable)."""
        metadata = load_policy(policy).metadata
        world = metadata.world
        house = metadata.world_details.get("house", {})
        furniture = house.get("furniture_channel")  # a training in the model says it
        if furniture is None:  # else the channels tell (a team's channel is in the model only)
            furniture = world.channels == FURNITURE_CHANNEL + 1
        return cls(
            resolution_m=world.resolution_m,
            furniture_channel=world.world_kind == HouseWorld.world_kind and furniture is True,
            wait_action=house.get("wait_action", True) is True,
        )


def make_house_agent(name: str, world: HouseWorld, seed: int, policy: Path | None = None) -> Agent:
    """Builds an agent by name for the house: baselines on the coarse grid, DPS-max on the full.

    Args:
        name: an agent name (``csweep_mj.agents``).
        world: the house world it will act in.
        seed: seed of the agent's own randomness.
        policy: checkpoint file (DPS-max only).

    Raises:
        ValueError: unknown name, a gridworld-only agent, or a policy for an agent that takes
            none.
    """
    if name == PersonFollowerAgent.name:
        raise ValueError(f"agent {name} follows person events, which only the gridworld has")
    team = getattr(world, "n_robots", 1) > 1
    if name in BASELINES or (team and name in TEAM_AGENTS):
        if policy is not None:
            raise ValueError(f"agent {name} takes no --policy")
        # make_agent gives a team's version where the house has several robots (agents.team)
        return CoarseAgent(world, lambda coarse: make_agent(name, coarse, seed), name)
    return make_agent(name, world, seed, policy)
