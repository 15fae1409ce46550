"""Why rho drifts: line 12's near-greedy TD errors, taken apart on a training's own replay data.

A training's resume file holds, per instance, the online weights theta, the target weights
theta^-, rho and the replay buffer at its last evaluation. On a sample of that buffer this
computes, with the double-DQN target ``y = r - rho + Q(s', argmax_a Q(s', a; theta); theta^-)``:

- ``Delta_G``: the mean TD error ``y - Q(s, a; theta)`` over line 12's near-greedy entries
  ``G`` (``|Q(s, a; theta) - max Q(s, .; theta)| < delta``), what Algorithm 1 moves rho by, and
  ``Delta_rest`` over the other entries;
- its parts, ``Delta_G = (mean_G r - rho) + residual_G - ahead_G``: the reward against rho, the
  target network's own Bellman residual ``Q(s', a*; theta^-) - Q(s, a; theta^-)``, and how far
  the online network runs ahead of the target at the same entries ``Q(s, a; theta) -
  Q(s, a; theta^-)``;
- the level of ``Q`` (mean greedy value) and its spread across free cells.

A resume file is written at an evaluation, a multiple of the sync period, just after line 15
made ``theta^- = theta``: there ``ahead_G`` is 0 and ``Delta`` is how far the targets stand
above the values, that is how much the coming sync period will raise ``Q`` (``eval/rho_probe.py``
watches inside the period).

Usage (a resume file of ``csweep grid train`` or of a sweep task)::

    .venv/bin/python eval/rho_drift.py RUN/i0.pt.resume --markdown OUT.md
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from csweep_mj.agents.qnet import QNet, masked_max
from csweep_mj.agents.r_learning import near_greedy
from csweep_mj.agents.replay import ReplayBuffer
from csweep_mj.core.gridworld import GridWorldSpec


@dataclass(frozen=True)
class DriftParts:
    """One instance's decomposition (every mean is over the sampled transitions)."""

    step: int
    instance: int
    last_dps: float
    rho: float
    near_greedy_share: float
    reward_all: float
    reward_g: float
    delta_g: float
    delta_rest: float
    residual_g: float
    ahead_g: float
    q_level: float
    q_spread: float


def _world_spec(config: dict) -> GridWorldSpec:
    world = {k: tuple(v) if isinstance(v, list) else v for k, v in config["world"].items()}
    return GridWorldSpec(**world)


def _buffer(state: dict, grid_shape: tuple[int, int], channels: int) -> ReplayBuffer:
    buffer = ReplayBuffer(
        capacity=len(state["obs_id"]),
        grid_shape=grid_shape,
        channels=channels,
        obs_capacity=len(state["robot"]),
        dtype=state["dynamic"].numpy().dtype.type,
    )
    buffer.load_state_dict(state)
    return buffer


def decompose(record: dict, step: int, samples: int, seed: int) -> DriftParts:
    """The decomposition of one instance's record of a resume file."""
    config = json.loads(record["config"])
    spec = _world_spec(config)
    channels, height, width = spec.make().observation_space.shape
    layers = None if config["network"] == "auto" else config["network"]
    net = QNet((height, width), channels, layers, seeds=(0,), backend="conv")
    online = record["params"].reshape(1, -1)
    target = record["target"].reshape(1, -1)
    rho = float(record["rho"])
    batch = _buffer(record["buffer"], (height, width), channels).sample(
        np.random.default_rng(seed), samples
    )
    obs = torch.from_numpy(batch.obs)[None]
    next_obs = torch.from_numpy(batch.next_obs)[None]
    free = torch.from_numpy(batch.free)[None]
    next_free = torch.from_numpy(batch.next_free)[None]
    actions = torch.from_numpy(batch.actions)[None]
    rewards = torch.from_numpy(batch.rewards).double()
    with torch.no_grad():
        q_now, q_now_target = (net(obs, p)[0].double() for p in (online, target))
        q_next, q_next_target = (net(next_obs, p)[0].double() for p in (online, target))
    next_q = torch.where(next_free[0], q_next, torch.tensor(-torch.inf, dtype=torch.float64))
    a_star = next_q.argmax(dim=-1, keepdim=True)
    q_max_next = q_next_target.gather(-1, a_star).squeeze(-1)
    taken = actions[0].unsqueeze(-1)
    q_sa = q_now.gather(-1, taken).squeeze(-1)
    q_sa_target = q_now_target.gather(-1, taken).squeeze(-1)
    td = rewards - rho + q_max_next - q_sa
    g = near_greedy(q_now[None], actions, free, config["delta"])[0]
    best = masked_max(q_now[None], free)[0]
    worst = -masked_max(-q_now[None], free)[0]
    evaluations = record["evaluations"].tolist()

    def mean(values: torch.Tensor, where: torch.Tensor) -> float:
        return float(values[where].mean()) if bool(where.any()) else float("nan")

    every = torch.ones_like(g)
    return DriftParts(
        step=step,
        instance=int(spec.instance),
        last_dps=float(evaluations[-1][1]) if evaluations else float("nan"),
        rho=rho,
        near_greedy_share=float(g.double().mean()),
        reward_all=mean(rewards, every),
        reward_g=mean(rewards, g),
        delta_g=mean(td, g),
        delta_rest=mean(td, ~g),
        residual_g=mean(q_max_next - q_sa_target, g),
        ahead_g=mean(q_sa - q_sa_target, g),
        q_level=float(best.mean()),
        q_spread=float((best - worst).mean()),
    )


HEADER = (
    "| instance | step | last eval DPS | rho | share in G | mean r (all) | mean r (G) "
    "| Delta_G | Delta (rest) | residual_G | ahead_G | Q level | Q spread |\n"
    "|---|---|---|---|---|---|---|---|---|---|---|---|---|"
)


def row(p: DriftParts) -> str:
    """One table row."""
    values = (
        p.last_dps, p.rho, p.near_greedy_share, p.reward_all, p.reward_g, p.delta_g,
        p.delta_rest, p.residual_g, p.ahead_g, p.q_level, p.q_spread,
    )
    return f"| {p.instance} | {p.step:,} | " + " | ".join(f"{v:+.4f}" for v in values) + " |"


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("resume", type=Path, nargs="+", help="resume files")
    parser.add_argument("--samples", type=int, default=4096, help="transitions per instance")
    parser.add_argument("--seed", type=int, default=0, help="seed of the sample")
    parser.add_argument("--markdown", type=Path, default=None, help="write the table here")
    args = parser.parse_args(argv)
    if args.samples < 1:
        parser.error("--samples must be at least 1")
    if args.markdown is not None and args.markdown.exists():
        parser.error(f"{args.markdown} exists")
    lines = [HEADER]
    for path in args.resume:
        try:
            state = torch.load(path, weights_only=True)
        except (OSError, RuntimeError) as exc:
            print(f"error: cannot read {path} ({exc})", file=sys.stderr)
            return 2
        for record in state["instances"]:
            if "params" in record:
                lines.append(row(decompose(record, int(state["step"]), args.samples, args.seed)))
    text = "\n".join(lines) + "\n"
    if args.markdown is None:
        sys.stdout.write(text)
    else:
        args.markdown.write_text(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
