"""Ships a finished sweep task's policies under ``policies/grid/`` with their model cards.

Each instance's policy file is copied to ``OUT/<events>_b<bound>_i<instance>.pt``, its curve
drawn beside it (``_curve.png``, as ``csweep curve`` draws it) and its card (``.md``) written
from what the sweep recorded: the policy's metadata and training history (every evaluation's
DPS and rho) and the task's ``result.json`` (the comparison of the kept weights with every
baseline, on the task's seeds).

Usage::

    .venv/bin/python eval/grid_cards.py eval/paper_grid/sweep/periodic_b1_telescoping \\
        --out policies/grid --wall-min 64 [--force]
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from rho_rules import history_summary  # eval/ is the script's folder, first on sys.path

from csweep_mj.agents.checkpoint import CheckpointError, atomic_write, load_policy
from csweep_mj.agents.curves import plot_curve, policy_curve

BASELINES = ("adt-greedy", "adt-greedy-total")


def _pct(value: float) -> str:
    return f"{value:+.1f}%"


def evaluation_table(history: dict[str, Any], best_step: int) -> list[str]:
    """The evaluation curve: step, greedy DPS, rho and rho's distance from that DPS."""
    lines = [
        "| step | greedy evaluation DPS | rho | rho - DPS |",
        "|---|---|---|---|",
    ]
    for step, dps, rho in history["evaluations"]:
        mark = " (kept)" if step == best_step else ""
        lines.append(f"| {step:,}{mark} | {dps:.4f} | {rho:+.4f} | {rho - dps:+.4f} |")
    return lines


def comparison_table(runs: list[dict[str, Any]]) -> list[str]:
    """Per seed: DPS-max's DPS and its differences against both readings of ADT-greedy."""
    head = "| seed | DPS-max DPS | " + " | ".join(
        f"{b} DPS | DPS vs {b} | ADT vs {b}" for b in BASELINES
    )
    lines = [head + " |", "|" + "---|" * (2 + 3 * len(BASELINES))]
    for run in runs:
        cells = [str(run["seed"]), f"{run['dps-max.dps']:.4f}"]
        for b in BASELINES:
            cells += [
                f"{run[f'{b}.dps']:.4f}",
                _pct(run[f"dps_diff_pct.{b}"]),
                _pct(run[f"adt_diff_pct.{b}"]),
            ]
        lines.append("| " + " | ".join(cells) + " |")
    means = ["**mean**", f"{statistics.fmean(r['dps-max.dps'] for r in runs):.4f}"]
    for b in BASELINES:
        means += [
            f"{statistics.fmean(r[f'{b}.dps'] for r in runs):.4f}",
            f"**{_pct(statistics.fmean(r[f'dps_diff_pct.{b}'] for r in runs))}**",
            f"**{_pct(statistics.fmean(r[f'adt_diff_pct.{b}'] for r in runs))}**",
        ]
    lines.append("| " + " | ".join(means) + " |")
    return lines


def card(
    task_dir: Path,
    task: dict[str, Any],
    result: dict[str, Any],
    instance: int,
    shipped: Path,
    wall_min: float,
) -> str:
    """The model card of ``instance``'s policy, shipped as ``shipped``."""
    policy = load_policy(task_dir / f"i{instance}.pt")
    meta = policy.metadata
    training = next(t for t in result["training"] if t["instance"] == instance)
    compared = next(c for c in result["comparison"]["instances"] if c["instance"] == instance)
    overall = result["comparison"]["overall"]
    history = meta.history
    if history is None:
        raise CheckpointError(f"{task_dir / f'i{instance}.pt'} has no training history")
    events, bound = task["events"], task["bound"]
    world = meta.world
    evaluations = history["evaluations"]
    last_rho = evaluations[-1][2]
    collapses = history_summary(history)
    instances = ",".join(str(i) for i in task["instances"])
    seeds = ",".join(str(s) for s in task["seeds"])
    lines = [
        f"# DPS-max policy: {events} events, bound {bound}, instance {instance} "
        f"({world.grid_shape[0]} x {world.grid_shape[1]} gridworld)",
        "",
        f"- **File:** `{shipped.as_posix()}`, the Q-network weights plus a metadata block: world "
        f"`{world.world_kind}`, map `{meta.world_details.get('map', '?')}` (sha256 "
        f"`{world.map_sha256[:8]}…`), grid {world.grid_shape[0]} x {world.grid_shape[1]}, "
        f"{world.channels} channels, alpha {world.alpha_per_s:g} /s, {meta.reward_mode} reward, "
        f"package {meta.package_version}.",
        "- **Network:** the scaled 20 x 20 encoder-decoder of `csweep_mj/agents/qnet.py`.",
        f"- **Origin:** instance {instance} of the sweep task `{task_dir.name}` (the paper's grid, "
        "`eval/paper_grid/`), copied here by `eval/grid_cards.py`; the file is the sweep's, "
        "byte for byte.",
        "",
        "## Training",
        "",
        "```sh",
        f".venv/bin/csweep sweep --events {events} --bounds {bound} --instances "
        f"{task['instances'][0]}-{task['instances'][-1]} --reward {task['reward']} \\",
        f"    --dir {task_dir.parent.as_posix()}",
        "```",
        "",
        f"- **Protocol:** the paper's, with every instance ({instances}) batched in one network "
        f"and training seed {task['train_seed']}. 50 epsilon-greedy decisions from a random cell, "
        f"then a reset. A greedy evaluation of {task['eval_duration_s']:,.0f} s from a random "
        f"start every {task['eval_interval_steps']:,} steps; the best weights are kept.",
        f"- **Stop:** the {task['max_steps']:,}-step cap, after {len(evaluations)} evaluations "
        f"({'the stopping rule ended it first' if history['stopped_early'] else 'the cap ended it'}"
        f"). The paper's rule (stop after {task['patience']} evaluations without a better DPS) "
        "cannot end a run before a cap of 10 evaluations; the cap is half the paper's average "
        "of about 400,000 steps, so the whole grid fits this 2-core machine "
        "(`eval/paper_grid/README.md`). The kept weights come from the evaluation below, "
        "and the evaluations after it did not beat them.",
        f"- **Wall time:** about {wall_min:.0f} minutes for the task's 8 instances together, "
        "one core, beside another task.",
        f"- **Kept weights:** from step {training['best_step']:,}, evaluation DPS "
        f"{training['eval_dps']:.4f}, rho {training['rho']:+.4f}.",
        "",
        "## Evaluation curve, and rho against the true DPS",
        "",
        f"![Greedy evaluation DPS and rho against training steps]({shipped.stem}_curve.png)",
        "",
        f"(`csweep curve {shipped.parent.name}/{shipped.stem} --out "
        f"{shipped.with_name(shipped.stem + '_curve.png').as_posix()}`)",
        "",
        "Each evaluation is one greedy run of the weights at that step (its DPS is the true DPS "
        "of that greedy policy over the run); rho is the trainer's average-reward estimate "
        "then, which should equal that DPS by the telescoping identity:",
        "",
        *evaluation_table(history, training["best_step"]),
        "",
        f"- rho does not track the DPS: it falls steadily, to {last_rho:+.3f} at the cap, while "
        "the common level of `Q` rises. `eval/rho_drift.md` shows why: with a target network, "
        "the TD errors that move rho in Algorithm 1 measure how well the network fits its "
        "targets, not rho's error, and every sync period the online network absorbs the gap "
        "between the mean reward and rho into that common rise.",
        f"- {collapses['collapses']} of the {collapses['evaluations'] - 1} evaluations after "
        f"the first fell below half the best DPS so far (a collapse). On periodic events at "
        "bound 1, the same 8 trainings with `--rho-rule observed` (beyond the paper: rho moved "
        "by the near-greedy mean reward) had none in 72, and their rho ended at the DPS (mean "
        "+0.119 against 0.118; `eval/rho_drift.md`).",
        "",
        "## Evaluation against both readings of ADT-greedy (same instance, same seeds)",
        "",
        f"The sweep's comparison: seeds {seeds} of {task['steps_s']:,} simulated seconds each, "
        "the paper's metrics (no warm-up; ADT over every event since the start), the same seeds "
        "for every agent (`result.json` of the task). The same comparison again:",
        "",
        "```sh",
        f".venv/bin/csweep grid compare --policy 'policies/grid/{events}_b{bound}_i{{instance}}.pt'"
        f" --events {events} --bound {bound} \\",
        f"    --instance {instances} --seeds {seeds} --steps {task['steps_s']} --warmup 0 --json",
        "```",
        "",
        *comparison_table(compared["runs"]),
        "",
        "- **Across instances** (the task's 8): "
        + "; ".join(
            f"{_pct(overall[f'dps_diff_pct.{b}']['mean'])} +- "
            f"{overall[f'dps_diff_pct.{b}']['std']:.1f}% DPS and "
            f"{_pct(overall[f'adt_diff_pct.{b}']['mean'])} +- "
            f"{overall[f'adt_diff_pct.{b}']['std']:.1f}% ADT against {b}"
            for b in BASELINES
        )
        + " (mean +- std over instances).",
        "",
    ]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("task_dir", type=Path, help="a finished sweep task's folder")
    parser.add_argument("--out", type=Path, required=True, help="folder of the shipped policies")
    parser.add_argument("--wall-min", type=float, required=True, help="the task's wall time")
    parser.add_argument("--force", action="store_true", help="replace shipped files")
    args = parser.parse_args(argv)
    try:
        task = json.loads((args.task_dir / "task.json").read_text())
        result = json.loads((args.task_dir / "result.json").read_text())
    except (OSError, ValueError) as exc:
        print(f"error: {args.task_dir} is not a finished sweep task ({exc})", file=sys.stderr)
        return 2
    if not args.out.is_dir():
        print(f"error: {args.out} is not a folder", file=sys.stderr)
        return 2
    names = [f"{task['events']}_b{task['bound']}_i{i}" for i in task["instances"]]
    taken = [
        p for n in names for p in (args.out / f"{n}.pt", args.out / f"{n}.md") if p.exists()
    ]
    if taken and not args.force:
        print(f"error: {taken[0]} exists (--force replaces)", file=sys.stderr)
        return 2
    for instance, name in zip(task["instances"], names, strict=True):
        shipped = args.out / f"{name}.pt"
        text = card(args.task_dir, task, result, instance, shipped, args.wall_min)
        for target, data in (
            (shipped, (args.task_dir / f"i{instance}.pt").read_bytes()),
            (args.out / f"{name}.md", text.encode()),
        ):
            atomic_write(target, lambda handle, data=data: handle.write(data))
        points, kept_step = policy_curve(shipped)
        curve_png = args.out / f"{name}_curve.png"
        plot_curve(points, curve_png, f"{shipped.name}: greedy evaluations", kept_step)
    return 0


if __name__ == "__main__":
    sys.exit(main())
