"""Model cards of the shipped team policies under ``policies/grid/`` (issue 31).

Each instance's policy (``grid train --robots N --team-channel``), copied byte for byte to
``OUT/<events>_b<bound>_i<instance>_team<N>.pt``, gets its curve drawn beside it
(``_curve.png``) and its card (``.md``) written from its metadata and training history and from
the team comparison of ``eval/team.sh`` that evaluated the shipped files
(``eval/team/<events>_b<bound>_n<N>_dps-team.json``): the instance's runs against team
ADT-greedy on the same seeds.

Usage::

    .venv/bin/python eval/team_cards.py eval/team/periodic_b1_n2_dps-team.json \\
        --out policies/grid --wall-min 40 [--force]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from grid_cards import evaluation_table  # eval/ is the script's folder, first on sys.path

from csweep_mj.agents.checkpoint import CheckpointError, atomic_write, load_policy
from csweep_mj.agents.curves import plot_curve, policy_curve


def runs_table(rows: list[dict[str, Any]], instance: int) -> list[str]:
    """Per seed: the team's DPS and ADT beside team ADT-greedy's, and each robot's detections."""
    mine = {(r["agent"], r["seed"]): r for r in rows if r["instance"] == instance}
    seeds = sorted({seed for _, seed in mine})
    lines = ["| seed | DPS-max team DPS | ADT-greedy team DPS | DPS vs ADT-greedy | "
             "DPS-max ADT (s) | ADT-greedy ADT (s) | detections per robot |",
             "|---|---|---|---|---|---|---|"]
    gains = []
    for seed in seeds:
        ours, theirs = mine[("dps-max", seed)], mine[("adt-greedy", seed)]
        gains.append(100.0 * (ours["dps"] - theirs["dps"]) / theirs["dps"])
        shares = " / ".join(str(r["detections"]) for r in ours["per_robot"])
        lines.append(f"| {seed} | {ours['dps']:.4f} | {theirs['dps']:.4f} | {gains[-1]:+.1f}% | "
                     f"{ours['adt']:.1f} | {theirs['adt']:.1f} | {shares} |")
    lines.append(f"| **mean** | | | **{statistics.fmean(gains):+.1f}%** | | | |")
    return lines


def card(shipped: Path, comparison: dict[str, Any], comparison_path: Path,
         wall_min: float) -> str:
    """The model card of the shipped team policy ``shipped``."""
    meta = load_policy(shipped).metadata
    history = meta.history
    if history is None:
        raise CheckpointError(f"{shipped} has no training history")
    details = meta.world_details
    events, bound, instance = details["events"], details["bound"], details["instance"]
    robots = details["robots"]
    world = meta.world
    setup = comparison["comparison"]
    seeds = ",".join(str(s) for s in setup["seeds"])
    instances = ",".join(str(i) for i in setup["instances"])
    stem = shipped.stem
    return "\n".join([
        f"# DPS-max team policy: {robots} robots, {events} events, bound {bound}, instance "
        f"{instance} ({world.grid_shape[0]} x {world.grid_shape[1]} gridworld, beyond the paper)",
        "",
        f"- **File:** `{shipped.as_posix()}`, the Q-network weights plus a metadata block: world "
        f"`{world.world_kind}`, map `{details.get('map', '?')}` (sha256 "
        f"`{world.map_sha256[:8]}…`), grid {world.grid_shape[0]} x {world.grid_shape[1]}, "
        f"{world.channels} channels (the paper's three and the team channel: the other robots' "
        f"cells and goals), alpha {world.alpha_per_s:g} /s, {meta.reward_mode} reward, "
        f"package {meta.package_version}.",
        f"- **Team:** {robots} robots in one gridworld (`core/team_gridworld.py`): one event "
        "field, an event counted once, asynchronous decisions. One network decides for every "
        "robot, each from its own seat (its cell in the robot channel, the others in the team "
        "channel); its training stored every robot's decisions in one replay buffer, the "
        "team's telescoping reward on each (`README.md`, robot teams).",
        "- **Network:** the scaled 20 x 20 encoder-decoder of `csweep_mj/agents/qnet.py`.",
        "- **Origin:** the file the training below wrote, copied here byte for byte; this card "
        "by `eval/team_cards.py`.",
        "",
        "## Training",
        "",
        "```sh",
        f".venv/bin/{meta.command}",
        "```",
        "",
        "- **Protocol:** the paper's Algorithm 1 with the drift-free rho rule "
        "(`--rho-rule observed`, beyond the paper: `eval/rho_drift.md`), the instances of the "
        "command batched in one network. 50 epsilon-greedy decisions of the team from random "
        "cells, then a reset. A step is one robot's decision. A greedy evaluation of 2,000 s "
        "every evaluation interval; the best weights are kept.",
        f"- **Stop:** the {history['evaluations'][-1][0]:,}-step cap, after "
        f"{len(history['evaluations'])} evaluations.",
        f"- **Wall time:** about {wall_min:.0f} minutes for the command's instances together, "
        "one core, beside other runs.",
        f"- **Kept weights:** from step {meta.training_steps:,}, evaluation DPS "
        f"{meta.eval_dps:.4f}, rho {meta.rho:+.4f}.",
        "",
        "## Evaluation curve",
        "",
        f"![Greedy evaluation DPS and rho against training steps]({stem}_curve.png)",
        "",
        f"(`csweep curve grid/{stem} --out {shipped.with_name(stem + '_curve.png').as_posix()}`)",
        "",
        *evaluation_table(history, meta.training_steps),
        "",
        "## Evaluation against team ADT-greedy (same instance, same seeds)",
        "",
        f"From `{comparison_path.as_posix()}` (`sh eval/team.sh`): seeds {seeds} of "
        f"{setup['steps_s']:,} simulated seconds each, no warm-up, the paper's metrics over the "
        "team. Team ADT-greedy shares one model of the rates and never picks a cell another "
        "robot stands on or drives to. The same comparison again:",
        "",
        "```sh",
        f".venv/bin/csweep grid compare --agent dps-max --policy "
        f"'grid/{events}_b{bound}_i{{instance}}_team{robots}' --baselines adt-greedy \\",
        f"    --events {events} --bound {bound} --instance {instances} --robots {robots} "
        f"--team-channel --seeds {seeds} \\",
        f"    --steps {setup['steps_s']} --warmup 0 --json",
        "```",
        "",
        *runs_table(comparison["rows"], instance),
        "",
    ])


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("comparison", type=Path, help="the team comparison (eval/team.sh)")
    parser.add_argument("--out", type=Path, required=True, help="folder of the shipped policies")
    parser.add_argument("--wall-min", type=float, required=True, help="the training's wall time")
    parser.add_argument("--force", action="store_true", help="replace cards and curves")
    args = parser.parse_args(argv)
    try:
        comparison = json.loads(args.comparison.read_text())
        instances = comparison["comparison"]["instances"]
        robots = comparison["comparison"]["world"]["robots"]
        events, bound = (comparison["comparison"]["world"][k] for k in ("events", "bound"))
    except (OSError, ValueError, KeyError) as exc:
        print(f"error: {args.comparison} is not a team comparison ({exc})", file=sys.stderr)
        return 2
    shipped = [args.out / f"{events}_b{bound}_i{i}_team{robots}.pt" for i in instances]
    missing = [p for p in shipped if not p.is_file()]
    taken = [p.with_suffix(".md") for p in shipped if p.with_suffix(".md").exists()]
    if missing or (taken and not args.force):
        problem = f"{missing[0]} is missing" if missing else f"{taken[0]} exists (--force)"
        print(f"error: {problem}", file=sys.stderr)
        return 2
    for policy in shipped:
        text = card(policy, comparison, args.comparison, args.wall_min)
        atomic_write(policy.with_suffix(".md"), lambda handle, text=text: handle.write(
            text.encode()))
        points, kept_step = policy_curve(policy)
        plot_curve(points, policy.with_name(policy.stem + "_curve.png"),
                   f"{policy.name}: greedy evaluations", kept_step)
    return 0


if __name__ == "__main__":
    sys.exit(main())
