"""The person experiment's open choices: what each person model lets any agent reach.

For every variant of the person model (a step per second or per robot decision; events that
last for ever or 10 s; a person that always moves or may stand still), the person-follower
oracle (the ceiling), both readings of ADT-greedy, coverage and random run the same seeds. The
ceiling over ADT-greedy is the most any agent could gain over it: the paper's +3922.6% needs a
ratio of about 40.

Usage::

    .venv/bin/python eval/person_models.py --out eval/person_models/results.md \
        --json eval/person_models/results.json
"""

from __future__ import annotations

import argparse
import itertools
import json
import os
import sys
from pathlib import Path

from csweep_mj.agents.checkpoint import atomic_write
from csweep_mj.core.gridworld import GridWorldSpec
from csweep_mj.experiments.grid_compare import Comparison, run_comparison

AGENTS = ("adt-greedy", "adt-greedy-total", "coverage", "random")
LIFETIMES_S = (None, 10.0)


def variants() -> list[GridWorldSpec]:
    """Every person model: step x lifetime x may-stay, the project's default first."""
    return [
        GridWorldSpec(
            events="person",
            bound=1,
            instance=0,
            person_step=step,
            lifetime_s=lifetime,
            person_may_stay=stay,
        )
        for step, lifetime, stay in itertools.product(
            ("second", "decision"), LIFETIMES_S, (False, True)
        )
    ]


def describe(spec: GridWorldSpec) -> str:
    life = "for ever" if spec.lifetime_s is None else f"{spec.lifetime_s:g} s"
    stay = "may stay" if spec.person_may_stay else "always moves"
    return f"step per {spec.person_step}, events last {life}, person {stay}"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="the Markdown table (.md)")
    parser.add_argument("--json", type=Path, required=True, help="every run (.json)")
    parser.add_argument("--seeds", default="0,1,2", help="run seeds a,b,c")
    parser.add_argument("--steps", type=int, default=20_000, help="simulated seconds per run")
    parser.add_argument("--workers", type=int, default=os.cpu_count() or 1)
    args = parser.parse_args()
    for path, suffix in ((args.out, ".md"), (args.json, ".json")):
        if path.suffix != suffix or not path.parent.is_dir():
            print(
                f"person_models: {path} must end in {suffix} in an existing folder", file=sys.stderr
            )
            return 2
    seeds = tuple(int(s) for s in args.seeds.split(","))
    documents = []
    for spec in variants():
        comparison = Comparison(
            world=spec,
            agent="person-follower",
            policies=(None,),
            baselines=AGENTS,
            instances=(0,),
            seeds=seeds,
            steps_s=args.steps,
        )
        documents.append(run_comparison(comparison, args.workers))
        print(f"done: {describe(spec)}", file=sys.stderr)
    lines = [
        "| person model | ceiling (person-follower) | "
        + " | ".join(AGENTS)
        + " | ceiling / adt-greedy |",
        "|" + "---|" * (len(AGENTS) + 3),
    ]
    for spec, document in zip(variants(), documents, strict=True):
        one = document["instances"][0]
        ceiling = one["person-follower.mean_dps"]
        cells = [describe(spec), f"{ceiling:.4f}"]
        cells += [f"{one[f'{agent}.mean_dps']:.4f}" for agent in AGENTS]
        greedy = one["adt-greedy.mean_dps"]
        cells.append(f"{ceiling / greedy:.1f}" if greedy else "-")
        lines.append("| " + " | ".join(cells) + " |")
    lines += [
        "",
        f"DPS, mean over seeds {args.seeds} of {args.steps:,} simulated seconds, bound 1, the "
        "paper's metrics (no warm-up); the upper bound on DPS is 0.3 (0.3 per decision for a "
        "step per decision).",
    ]
    table = "\n".join(lines) + "\n"
    text = json.dumps(documents, indent=1, sort_keys=True)
    atomic_write(args.json, lambda handle: handle.write(text.encode()))
    atomic_write(args.out, lambda handle: handle.write(table.encode()))
    print(table, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
