"""Agents that choose goal cells: DPS-max (learned), ADT-greedy (two readings), coverage patrol,
random."""

from __future__ import annotations

from pathlib import Path

from csweep_mj.agents.adt_greedy import AdtGreedyAgent, AdtGreedyTotalAgent
from csweep_mj.agents.coverage import CoverageAgent
from csweep_mj.agents.person_follower import PersonFollowerAgent
from csweep_mj.agents.random_agent import RandomAgent
from csweep_mj.core.world import Agent, SweepWorld

BASELINES = {
    AdtGreedyAgent.name: AdtGreedyAgent,
    AdtGreedyTotalAgent.name: AdtGreedyTotalAgent,
    CoverageAgent.name: CoverageAgent,
    RandomAgent.name: RandomAgent,
}
AGENT_NAMES = tuple(BASELINES)
RATES_ORACLE = "rates-oracle"
"""``RatesOracleAgent.name``, imported only when made (its ``scipy.stats`` takes about a second
to import, in every command that imports an agent)."""
ORACLES = (PersonFollowerAgent.name, RATES_ORACLE)
"""Agents that read what no agent may know (the world's event process): ceilings only."""
LEARNED = ("dps-max",)


def make_agent(name: str, world: SweepWorld, seed: int, policy: Path | None = None) -> Agent:
    """Builds an agent by name for ``world``.

    Args:
        name: one of ``AGENT_NAMES``, ``ORACLES`` or ``LEARNED``.
        world: the world it will act in.
        seed: seed of the agent's own randomness.
        policy: checkpoint file (learned agents only).

    Raises:
        ValueError: unknown name, or a policy given to an agent that takes none.
    """
    if getattr(world, "n_robots", 1) > 1 and name != "dps-max":
        return _team_agent(name, world, seed, policy)
    if name == "dps-max":  # a team's robots share the network, each deciding from its own view
        if policy is None:
            raise ValueError("agent dps-max needs --policy (a trained checkpoint)")
        from csweep_mj.agents.checkpoint import load_policy
        from csweep_mj.agents.dps_max import DpsMaxAgent

        return DpsMaxAgent.from_policy(world, load_policy(policy))
    if name not in (*BASELINES, *ORACLES):
        names = ", ".join((*BASELINES, *ORACLES, *LEARNED))
        raise ValueError(f"unknown agent {name!r} (choose {names})")
    if policy is not None:
        raise ValueError(f"agent {name} takes no --policy")
    if name == PersonFollowerAgent.name:
        return PersonFollowerAgent(world, seed)
    if name == RATES_ORACLE:
        from csweep_mj.agents.rates_oracle import RatesOracleAgent

        return RatesOracleAgent(world, seed)
    return BASELINES[name](world, seed)


def _team_agent(name: str, world: SweepWorld, seed: int, policy: Path | None) -> Agent:
    """The team version of agent ``name`` (``agents.team``).

    Raises:
        ValueError: an agent with no team version, or a policy.
    """
    from csweep_mj.agents.team import TEAM_AGENTS

    if name not in TEAM_AGENTS:
        raise ValueError(
            f"agent {name} has no team version (with --robots above 1: "
            f"{', '.join((*TEAM_AGENTS, *LEARNED))})"
        )
    if policy is not None:
        raise ValueError(f"agent {name} takes no --policy")
    return TEAM_AGENTS[name](world, seed)
