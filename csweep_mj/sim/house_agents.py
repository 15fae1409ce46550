"""Agents by name for the house: the baselines on the coarse decision grid, DPS-max on the full."""

from __future__ import annotations

from pathlib import Path

from csweep_mj.agents import BASELINES, Agent, make_agent
from csweep_mj.sim.decision_grid import CoarseAgent
from csweep_mj.sim.house_env import HouseWorld


def make_house_agent(name: str, world: HouseWorld, seed: int, policy: Path | None = None) -> Agent:
    """Builds an agent by name for the house: baselines on the coarse grid, DPS-max on the full.

    Args:
        name: an agent name (``csweep_mj.agents``).
        world: the house world it will act in.
        seed: seed of the agent's own randomness.
        policy: checkpoint file (DPS-max only).

    Raises:
        ValueError: unknown name, or a policy for an agent that takes none.
    """
    if name in BASELINES:
        if policy is not None:
            raise ValueError(f"agent {name} takes no --policy")
        return CoarseAgent(world, lambda coarse: BASELINES[name](coarse, seed), name)
    return make_agent(name, world, seed, policy)
