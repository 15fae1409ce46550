"""The paper's gridworld comparison (section V-B): an agent against baselines, in percent.

For each instance and run seed, the compared agent (DPS-max, or a baseline such as coverage) and
every baseline run the same world from the same seed; the percentage differences of DPS and ADT
(``100 * (agent / baseline - 1)``) are averaged over the seeds of an instance, then over the
instances, with the standard deviation over instances (the paper's Figure 3 error bars). The
baselines default to both readings of ADT-greedy (``csweep_mj.agents.adt_greedy``).

A difference against a baseline that detected nothing (DPS 0, or no ADT) is undefined: it is
``None`` in the rows and left out of the means, and the tables say how many were left out.
"""

from __future__ import annotations

import math
import statistics
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any

from csweep_mj.agents import make_agent
from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.gridworld import GridWorldSpec
from csweep_mj.experiments.pool import map_in_workers
from csweep_mj.paths import resolve_shipped

BASELINES = ("adt-greedy", "adt-greedy-total")
"""Both readings of the paper's baseline rule."""


@dataclass(frozen=True)
class GridRun:
    """One agent's run on one instance.

    Attributes:
        world: the world's recipe (its ``instance`` set).
        agent: the agent's name.
        policy: its checkpoint (learned agents), else None.
        seed: the run seed.
        steps_s: simulated seconds measured.
        warmup_s: simulated seconds run first, not measured.
    """

    world: GridWorldSpec
    agent: str
    policy: str | None
    seed: int
    steps_s: int
    warmup_s: int


def run_grid_agent(run: GridRun) -> dict[str, Any]:
    """One run's measure (``RunMeasure``'s fields) with its instance, agent and seed."""
    world = run.world.make()
    policy = None if run.policy is None else resolve_shipped("policies", run.policy)
    agent = make_agent(run.agent, world, seed=run.seed, policy=policy)
    measure = evaluate(world, agent, seed=run.seed, steps_s=run.steps_s, warmup_s=run.warmup_s)
    row = {
        "instance": run.world.instance,
        "agent": run.agent,
        "seed": run.seed,
        **measure.as_dict(),
    }
    if run.world.robots > 1:  # a team's DPS and ADT above; each robot's share here
        row["per_robot"] = world.per_robot()
    return row


@dataclass(frozen=True)
class Comparison:
    """Which runs a comparison makes.

    Attributes:
        world: the world's recipe; each instance replaces its ``instance``.
        agent: the compared agent.
        policies: its checkpoint for each instance, in ``instances``' order (None: the agent
            takes none).
        baselines: the agents it is compared with.
        instances: the instance seeds.
        seeds: the run seeds, the same for every agent.
        steps_s: simulated seconds measured per run.
        warmup_s: simulated seconds run first (0: the paper's metrics).
    """

    world: GridWorldSpec
    agent: str
    policies: tuple[str | None, ...]
    baselines: tuple[str, ...]
    instances: tuple[int, ...]
    seeds: tuple[int, ...]
    steps_s: int
    warmup_s: int = 0

    def policy_for(self, instance: int) -> str | None:
        """The compared agent's checkpoint for ``instance``."""
        return self.policies[self.instances.index(instance)]

    def runs(self) -> list[GridRun]:
        """Every run: instance by instance, seed by seed, the agent first, then the baselines."""
        return [
            GridRun(
                world=replace(self.world, instance=instance),
                agent=name,
                policy=self.policy_for(instance) if name == self.agent else None,
                seed=seed,
                steps_s=self.steps_s,
                warmup_s=self.warmup_s,
            )
            for instance in self.instances
            for seed in self.seeds
            for name in (self.agent, *self.baselines)
        ]


def run_comparison(
    comparison: Comparison, workers: int, progress: Callable[[int, int], None] | None = None
) -> dict[str, Any]:
    """Runs ``comparison`` on ``workers`` processes and summarises it (``summarise``)."""
    rows = map_in_workers(run_grid_agent, comparison.runs(), workers, progress)
    return summarise(comparison, rows)


def percent_difference(value: float | None, reference: float | None) -> float | None:
    """``100 * (value / reference - 1)``; None where either is missing or the reference is 0."""
    if value is None or reference is None or reference == 0 or math.isnan(reference):
        return None
    return 100.0 * (value / reference - 1.0)


def _mean(values: Sequence[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return statistics.fmean(present) if present else None


def _std(values: Sequence[float | None]) -> float | None:
    present = [v for v in values if v is not None]
    return statistics.stdev(present) if len(present) > 1 else None


def summarise(comparison: Comparison, rows: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The comparison's document: every run, each instance's means over seeds, and per baseline
    the mean and standard deviation over instances of those means.

    Args:
        comparison: what was run.
        rows: ``run_grid_agent``'s rows, in ``comparison.runs()``'s order.
    """
    by_key = {(r["instance"], r["seed"], r["agent"]): r for r in rows}
    agent = comparison.agent
    instances = []
    for instance in comparison.instances:
        runs = []
        for seed in comparison.seeds:
            mine = by_key[instance, seed, agent]
            run: dict[str, Any] = {
                "seed": seed,
                f"{agent}.dps": mine["dps"],
                f"{agent}.adt": mine["adt"],
            }
            for base in comparison.baselines:
                theirs = by_key[instance, seed, base]
                run[f"{base}.dps"], run[f"{base}.adt"] = theirs["dps"], theirs["adt"]
                run[f"dps_diff_pct.{base}"] = percent_difference(mine["dps"], theirs["dps"])
                run[f"adt_diff_pct.{base}"] = percent_difference(mine["adt"], theirs["adt"])
            runs.append(run)
        one: dict[str, Any] = {
            "instance": instance,
            "policy": comparison.policy_for(instance),
            "runs": runs,
            f"{agent}.mean_dps": _mean([r[f"{agent}.dps"] for r in runs]),
        }
        for base in comparison.baselines:
            one[f"{base}.mean_dps"] = _mean([r[f"{base}.dps"] for r in runs])
            for metric in ("dps", "adt"):
                one[f"mean_{metric}_diff_pct.{base}"] = _mean(
                    [r[f"{metric}_diff_pct.{base}"] for r in runs]
                )
        instances.append(one)
    overall: dict[str, Any] = {}
    for base in comparison.baselines:
        for metric in ("dps", "adt"):
            per_instance = [one[f"mean_{metric}_diff_pct.{base}"] for one in instances]
            overall[f"{metric}_diff_pct.{base}"] = {
                "mean": _mean(per_instance),
                "std": _std(per_instance),
                "left_out": sum(
                    r[f"{metric}_diff_pct.{base}"] is None for one in instances for r in one["runs"]
                ),
            }
    return {
        "comparison": {**asdict(comparison), "world": comparison.world.as_record()},
        "instances": instances,
        "overall": overall,
        "rows": list(rows),
    }


def _pct(value: float | None) -> str:
    return "-" if value is None else f"{value:+.1f}%"


def _pm(cell: dict[str, Any]) -> str:
    if cell["mean"] is None:
        return "-"
    std = "" if cell["std"] is None else f" +- {cell['std']:.1f}"
    return f"{cell['mean']:+.1f}{std}%"


def markdown_table(document: dict[str, Any]) -> str:
    """The comparison as Markdown: a row per instance (mean DPS of each agent, differences
    against each baseline), then the mean +- std over instances."""
    comparison = document["comparison"]
    agent, baselines = comparison["agent"], comparison["baselines"]
    head = ["instance", f"{agent} DPS", *(f"{b} DPS" for b in baselines)]
    for base in baselines:
        head += [f"DPS vs {base}", f"ADT vs {base}"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for one in document["instances"]:
        cells = [str(one["instance"]), f"{one[f'{agent}.mean_dps']:.4f}"]
        cells += [f"{one[f'{b}.mean_dps']:.4f}" for b in baselines]
        for base in baselines:
            cells += [
                _pct(one[f"mean_dps_diff_pct.{base}"]),
                _pct(one[f"mean_adt_diff_pct.{base}"]),
            ]
        lines.append("| " + " | ".join(cells) + " |")
    overall = document["overall"]
    cells = ["**mean +- std**", "", *("" for _ in baselines)]
    for base in baselines:
        cells += [f"**{_pm(overall[f'dps_diff_pct.{base}'])}**"]
        cells += [f"**{_pm(overall[f'adt_diff_pct.{base}'])}**"]
    lines.append("| " + " | ".join(cells) + " |")
    n_runs = len(comparison["seeds"])
    warm = f" after {comparison['warmup_s']:g} s of warm-up" if comparison["warmup_s"] else ""
    lines += [
        "",
        f"Each instance: the mean over {n_runs} runs (seeds "
        f"{', '.join(map(str, comparison['seeds']))}) of {comparison['steps_s']:,} simulated "
        f"seconds{warm}, the same seeds for every agent; differences are {agent}'s over each "
        "baseline's, averaged over seeds, then over instances (+- the standard deviation over "
        "instances).",
    ]
    left_out = {k: v["left_out"] for k, v in overall.items() if v["left_out"]}
    if left_out:
        lines.append(
            "Left out (a baseline with no detection or no ADT): "
            + ", ".join(f"{k} {v} runs" for k, v in sorted(left_out.items()))
            + "."
        )
    return "\n".join(lines) + "\n"
