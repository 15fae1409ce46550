"""How far from the best possible? Every agent as a fraction of the rates oracle (issue 34).

For each events x bound task it runs ``rates-oracle`` (``csweep_mj/agents/rates_oracle.py``:
ADT-greedy's planner with the true sources, no phase) on the paper grid sweep's instances and
seeds, then sets beside it the sweep's own runs of DPS-max, both ADT-greedy readings and the
coverage patrol (the same seeds and lengths; ``eval/paper_grid/sweep/<task>/result.json``). Each
agent's DPS is given as a fraction of the oracle's and of the sum of the rates
(``dps_upper_bound``), per instance (means over seeds) and as the mean +- std over instances.

Usage (from the repository root)::

    .venv/bin/python eval/rates_oracle.py \
        --out eval/grid_compare/rates_oracle/rates_oracle [--workers 2]

writes ``rates_oracle.json`` (every oracle run and every fraction) and ``rates_oracle.md``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from csweep_mj.core.files import atomic_write
from csweep_mj.core.gridworld import GridWorldSpec
from csweep_mj.experiments.grid_compare import Comparison, run_comparison

SWEEP = Path("eval/paper_grid/sweep")
TASKS = (("periodic", 1), ("binomial", 1), ("periodic", 6), ("binomial", 6))
AGENTS = ("dps-max", "adt-greedy", "adt-greedy-total", "coverage")
ORACLE = "rates-oracle"


def _per_instance(rows: list[dict[str, Any]], agent: str) -> dict[int, float]:
    """Each instance's mean DPS over its seeds, for ``agent``."""
    by_instance: dict[int, list[float]] = {}
    for row in rows:
        if row["agent"] == agent:
            by_instance.setdefault(row["instance"], []).append(row["dps"])
    return {i: statistics.fmean(v) for i, v in sorted(by_instance.items())}


def _pm(values: list[float]) -> dict[str, float]:
    return {"mean": statistics.fmean(values), "std": statistics.stdev(values)}


def task_table(events: str, bound: int, workers: int) -> dict[str, Any]:
    """The oracle's runs for one task and every agent's fractions."""
    sweep = json.loads((SWEEP / f"{events}_b{bound}_telescoping" / "result.json").read_text())
    setting = sweep["comparison"]["comparison"]
    comparison = Comparison(
        world=GridWorldSpec(events=events, bound=bound),
        agent=ORACLE,
        policies=tuple(None for _ in setting["instances"]),
        baselines=(),
        instances=tuple(setting["instances"]),
        seeds=tuple(setting["seeds"]),
        steps_s=setting["steps_s"],
    )
    oracle_rows = run_comparison(comparison, workers)["rows"]
    rows = sweep["comparison"]["rows"] + oracle_rows
    oracle = _per_instance(rows, ORACLE)
    rates = {r["instance"]: r["dps_upper_bound"] for r in oracle_rows}
    fractions: dict[str, Any] = {}
    for agent in (*AGENTS, ORACLE):
        dps = _per_instance(rows, agent)
        of_oracle = [dps[i] / oracle[i] for i in oracle]
        of_rates = [dps[i] / rates[i] for i in oracle]
        fractions[agent] = {
            "dps": dps,
            "of_oracle": _pm(of_oracle),
            "of_rates": _pm(of_rates),
            "instances_below_oracle": sum(dps[i] < oracle[i] for i in oracle),
        }
    return {"events": events, "bound": bound, "oracle_runs": oracle_rows, "agents": fractions}


def markdown(tables: list[dict[str, Any]]) -> str:
    """The report's table: a row per task, a column pair per agent."""
    head = ["task", *(f"{a}: of oracle / of rates" for a in (*AGENTS, ORACLE))]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for table in tables:
        cells = [f"{table['events']}, bound {table['bound']}"]
        for agent in (*AGENTS, ORACLE):
            one = table["agents"][agent]
            o, r = one["of_oracle"], one["of_rates"]
            cells.append(
                f"{100 * o['mean']:.0f} +- {100 * o['std']:.0f}% / "
                f"{100 * r['mean']:.0f} +- {100 * r['std']:.0f}%"
            )
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="OUT.json and OUT.md")
    parser.add_argument("--workers", type=int, default=1, help="worker processes")
    args = parser.parse_args(argv)
    if not args.out.parent.is_dir():
        print(f"error: folder {args.out.parent} does not exist", file=sys.stderr)
        return 2
    tables = [task_table(events, bound, args.workers) for events, bound in TASKS]
    document = json.dumps({"tasks": tables}, indent=1, sort_keys=True) + "\n"
    atomic_write(args.out.with_suffix(".json"), lambda h: h.write(document.encode()))
    table = markdown(tables)
    atomic_write(args.out.with_suffix(".md"), lambda h: h.write(table.encode()))
    print(table, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
