"""Watches Algorithm 1's rho update from inside a training run, update by update.

Trains one gridworld instance with the trainer's own steps (``GroupTrainer.begin_step``, ``act``
and ``r_learning_update``, the trainer's one-thing-at-a-time path, which gives the same bits as
its default) and records, at every update, over line 12's near-greedy entries ``G``:

- ``Delta_G``, the mean TD error that moves rho (``y - Q(s, a; theta)``);
- ``ahead_G``, how far the online network runs ahead of the target at those entries,
  ``Q(s, a; theta) - Q(s, a; theta^-)``;
- the mean reward of ``G`` against rho, and the level of ``Q`` on the batch.

It prints two Markdown tables: these means by the update's place within the target network's
sync period (line 15's tau), and rho, the level of ``Q`` and the means by blocks of steps.

Usage::

    .venv/bin/python eval/rho_probe.py --events periodic --bound 1 --instance 0 \\
        --steps 30000 [--rho-rule observed] > OUT.md
"""

from __future__ import annotations

import argparse
import sys
from collections import defaultdict

import numpy as np
import torch

from csweep_mj.agents.r_learning import r_learning_update
from csweep_mj.agents.trainer import GroupTrainer, RLearningConfig
from csweep_mj.core.gridworld import GridWorldSpec

PHASE_BINS = 10
"""Sync-period bins of the first table."""


def probe(config: RLearningConfig, steps: int, block_steps: int) -> tuple[list[str], list[str]]:
    """Runs ``steps`` training steps; returns the two tables' lines."""
    trainer = GroupTrainer([config], ["unused.pt"])  # nothing is written: no run(), no save
    tau = config.target_sync_steps
    phase: dict[int, list[tuple[float, float, float]]] = defaultdict(list)
    blocks: dict[int, list[tuple[float, float, float, float, float]]] = defaultdict(list)
    with trainer.cpu_threads():
        for _ in range(steps):
            start = trainer.begin_step()
            with torch.no_grad():
                q_now = trainer.net(start.inputs[:, :1])[:, 0]
            trainer.act(q_now, start.free_now)
            if start.batch is None:
                continue
            batch = start.batch
            with torch.no_grad():  # both networks' Q(s_j, .) before line 10's step
                q = trainer.net(batch.obs, (trainer.net.params, trainer.target))
            actions = batch.actions[0][:, None]
            q_sa_online = q[0].gather(-1, actions).squeeze(-1).double()
            q_sa_target = q[1].gather(-1, actions).squeeze(-1).double()
            rho = float(trainer.rho[0])
            update = r_learning_update(
                trainer.net,
                trainer.target,
                trainer.optimizer,
                batch,
                trainer.rho,
                trainer.step,
                config,
            )
            trainer.rho = update.rho
            g = update.near_greedy[0]
            if not bool(g.any()):
                continue
            td = update.td_errors[0].double()
            ahead = q_sa_online - q_sa_target
            rewards = batch.rewards[0].double()
            index = (trainer.step - 1) % tau * PHASE_BINS // tau
            phase[index].append((float(td[g].mean()), float(ahead[g].mean()), float(td.mean())))
            blocks[(trainer.step - 1) // block_steps].append(
                (
                    rho,
                    float(q_sa_online.mean()),
                    float(td[g].mean()),
                    float(ahead[g].mean()),
                    float(rewards[g].mean()) - rho,
                )
            )
    phase_lines = [
        "| place in the sync period (updates) | mean Delta_G | mean ahead_G | mean Delta (all) "
        "| updates |",
        "|---|---|---|---|---|",
    ]
    for index in sorted(phase):
        values = np.array(phase[index])
        lo, hi = index * tau // PHASE_BINS, (index + 1) * tau // PHASE_BINS - 1
        means = values.mean(axis=0)
        phase_lines.append(
            f"| {lo}-{hi} | {means[0]:+.4f} | {means[1]:+.4f} | {means[2]:+.4f} | {len(values)} |"
        )
    block_lines = [
        "| steps | rho (end) | mean Q(s, a) | mean Delta_G | mean ahead_G | mean r_G - rho |",
        "|---|---|---|---|---|---|",
    ]
    for index in sorted(blocks):
        values = np.array(blocks[index])
        means = values.mean(axis=0)
        block_lines.append(
            f"| {index * block_steps:,}-{(index + 1) * block_steps:,} | {values[-1, 0]:+.4f} | "
            f"{means[1]:.3f} | {means[2]:+.4f} | {means[3]:+.4f} | {means[4]:+.4f} |"
        )
    return phase_lines, block_lines


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--events", default="periodic")
    parser.add_argument("--bound", type=int, default=1)
    parser.add_argument("--instance", type=int, default=0)
    parser.add_argument("--steps", type=int, default=30_000)
    parser.add_argument("--block-steps", type=int, default=5_000)
    parser.add_argument("--rho-rule", default="auto")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    world = GridWorldSpec(events=args.events, bound=args.bound, instance=args.instance)
    config = RLearningConfig(
        world=world, rho_rule=args.rho_rule, seed=args.seed, threads=1, overlap=False
    )
    phase_lines, block_lines = probe(config, args.steps, args.block_steps)
    print(f"{args.events}, bound {args.bound}, instance {args.instance}, rho rule "
          f"{args.rho_rule}, {args.steps:,} steps, seed {args.seed}\n")
    print("\n".join(phase_lines) + "\n")
    print("\n".join(block_lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
