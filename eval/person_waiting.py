"""How the person policies behave: the share of decisions that are waits (the goal is the robot's
own cell) and the mean shortest-path distance to the person when deciding, beside the DPS.

The issue's probe found the default-model person policies waiting 91-99% of the time, 9-11
cells from the person. This measures that for every person policy under ``policies/grid/``,
each on its own person model (read from its metadata), over one 20,000 s run per seed.

Usage::

    .venv/bin/python eval/person_waiting.py --seeds 0,1,2 > eval/person_models/waiting.md
"""

from __future__ import annotations

import argparse
import statistics
import sys

import numpy as np

from csweep_mj.agents import make_agent
from csweep_mj.agents.checkpoint import load_policy
from csweep_mj.core.gridworld import GridWorldSpec
from csweep_mj.paths import POLICIES_DIR

SPEC_FIELDS = ("events", "bound", "instance", "lifetime_s", "person_channel", "person_step",
               "person_may_stay", "alpha_per_s")


def behaviour(policy: str, seed: int, steps_s: float) -> tuple[float, float, float]:
    """(share of waits, mean path distance to the person in cells, DPS) of one run."""
    details = load_policy(policy).metadata.world_details
    spec = GridWorldSpec(**{k: details[k] for k in SPEC_FIELDS if k in details})
    world = spec.make()
    agent = make_agent("dps-max", world, seed=seed, policy=policy)
    obs, info = world.reset(seed=seed, options={"time_limit_s": steps_s})
    agent.reset(obs, info)
    waits, distances, truncated = [], [], False
    while not truncated:
        robot, person = world.robot_cell, world.events.person_cell
        action = agent.act(obs, info)
        waits.append(action == robot)
        distances.append(world.shortest_paths.distance(robot, person))  # 1 cell per second
        obs, reward, _, truncated, info = world.step(action)
        agent.observe(action, reward, obs, info)
    return float(np.mean(waits)), float(np.mean(distances)), world.metrics.dps(world.time_s)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", default="0,1,2")
    parser.add_argument("--steps", type=float, default=20_000.0)
    args = parser.parse_args()
    seeds = [int(s) for s in args.seeds.split(",")]
    print("| policy | reward | waits | distance to the person (cells) | DPS |")
    print("|---|---|---|---|---|")
    for path in sorted((POLICIES_DIR / "grid").glob("person*.pt")):
        runs = [behaviour(str(path), seed, args.steps) for seed in seeds]
        wait, distance, dps = (statistics.fmean(r[k] for r in runs) for k in range(3))
        reward = load_policy(path).metadata.reward_mode
        print(f"| `{path.name}` | {reward} | {100 * wait:.0f}% | {distance:.1f} | {dps:.4f} |")
        sys.stdout.flush()
    print(f"\nMeans over seeds {args.seeds} of {args.steps:,.0f} simulated seconds each.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
