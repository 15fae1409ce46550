"""Compares the training histories of policies trained under two rho rules, instance by instance.

Each policy file's metadata holds its training history (every greedy evaluation's DPS and rho).
For each instance this prints the best evaluation DPS and its step, the collapses (evaluations
whose DPS fell below half the best so far, after the first), and rho against the last
evaluation's DPS, for both sets.

Usage::

    .venv/bin/python eval/rho_rules.py \\
        --a 'eval/paper_grid/sweep/periodic_b1_telescoping/i{instance}.pt' --a-name td-error \\
        --b 'eval/rho_drift/observed/i{instance}.pt' --b-name observed --instances 0-7
"""

from __future__ import annotations

import argparse
import statistics
import sys

from csweep_mj.agents.checkpoint import CheckpointError, load_policy

COLLAPSE_SHARE = 0.5
"""An evaluation below this share of the best DPS so far is a collapse."""


def summary(path: str) -> dict[str, float]:
    """``history_summary`` of one policy file's training history."""
    history = load_policy(path).metadata.history
    if history is None:
        raise CheckpointError(f"{path} has no training history (unfinished, or trained before)")
    return history_summary(history)


def history_summary(history: dict) -> dict[str, float]:
    """Best DPS, its step, collapses, last DPS and last rho of a training history."""
    evaluations = history["evaluations"]
    best, best_step, collapses = -1.0, 0, 0
    for step, dps, _ in evaluations:
        if best > 0 and dps < COLLAPSE_SHARE * best:
            collapses += 1
        if dps > best:
            best, best_step = dps, step
    return {
        "best": best,
        "best_step": best_step,
        "collapses": collapses,
        "evaluations": len(evaluations),
        "last_dps": evaluations[-1][1],
        "last_rho": evaluations[-1][2],
    }


def _instances(text: str) -> list[int]:
    if "-" in text:
        lo, hi = text.split("-")
        return list(range(int(lo), int(hi) + 1))
    return [int(v) for v in text.split(",")]


def main(argv: list[str] | None = None) -> int:
    """Command line entry point."""
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--a", required=True, help="policy path with {instance}")
    parser.add_argument("--b", required=True, help="policy path with {instance}")
    parser.add_argument("--a-name", default="a")
    parser.add_argument("--b-name", default="b")
    parser.add_argument("--instances", type=_instances, default=list(range(8)))
    args = parser.parse_args(argv)
    sets = ((args.a_name, args.a), (args.b_name, args.b))
    head = "| instance | " + " | ".join(
        f"{n}: best DPS (step) | {n}: collapses | {n}: last DPS, rho" for n, _ in sets
    )
    lines = [head + " |", "|---|" + "---|" * (3 * len(sets))]
    totals: dict[str, list[dict[str, float]]] = {n: [] for n, _ in sets}
    try:
        for instance in args.instances:
            cells = [str(instance)]
            for name, pattern in sets:
                s = summary(pattern.format(instance=instance))
                totals[name].append(s)
                cells += [
                    f"{s['best']:.4f} ({s['best_step']:,})",
                    f"{s['collapses']} of {s['evaluations'] - 1}",
                    f"{s['last_dps']:.4f}, {s['last_rho']:+.4f}",
                ]
            lines.append("| " + " | ".join(cells) + " |")
    except (CheckpointError, OSError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    cells = ["**mean**"]
    for name, _ in sets:
        runs = totals[name]
        cells += [
            f"{statistics.fmean(s['best'] for s in runs):.4f}",
            f"{sum(s['collapses'] for s in runs)} of {sum(s['evaluations'] - 1 for s in runs)}",
            f"{statistics.fmean(s['last_dps'] for s in runs):.4f}, "
            f"{statistics.fmean(s['last_rho'] for s in runs):+.4f}",
        ]
    lines.append("| " + " | ".join(cells) + " |")
    print("\n".join(lines))
    return 0


if __name__ == "__main__":
    sys.exit(main())
