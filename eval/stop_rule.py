"""The paper's stop rule against the 200,000-step cap, instance by instance (issue 34, item 2).

Reads two sweep results of one task (``result.json``: the task trained to the paper's rule with
a safety cap, and the same task at the 200,000-step cap), checks that their baselines ran the
same seeds to the same figures (so the comparison is paired), and writes a Markdown table: each
instance's steps trained, what stopped it (the rule, or the cap), its best evaluation's step,
and DPS and ADT (means over the comparison's seeds) of both policies and of ADT-greedy; then the
means over the instances and the paired difference of the two policies.

Usage::

    .venv/bin/python eval/stop_rule.py \\
        eval/paper_grid/stop_rule/periodic_b1_telescoping/result.json \\
        eval/paper_grid/sweep/periodic_b1_telescoping/result.json \\
        --out eval/paper_grid/stop_rule/stop_rule.md
"""

from __future__ import annotations

import argparse
import json
import statistics
import sys
from pathlib import Path

from csweep_mj.core.files import atomic_write
from csweep_mj.experiments.grid_compare import percent_difference

BASELINE = "adt-greedy"


def instance_rows(result: dict) -> dict[int, dict]:
    """Each instance's training record and mean DPS and ADT of DPS-max and ``BASELINE``."""
    training = {t["instance"]: t for t in result["training"]}
    rows = {}
    for one in result["comparison"]["instances"]:
        runs = one["runs"]
        rows[one["instance"]] = {
            "training": training[one["instance"]],
            "runs": runs,
            **{
                f"{agent}.{metric}": statistics.fmean(r[f"{agent}.{metric}"] for r in runs)
                for agent in ("dps-max", BASELINE)
                for metric in ("dps", "adt")
            },
        }
    return rows


def same_baseline(a: dict, b: dict) -> bool:
    """Whether ``BASELINE`` ran the same seeds to the same figures in both instance rows."""
    keys = ("seed", f"{BASELINE}.dps", f"{BASELINE}.adt")
    return [[r[k] for k in keys] for r in a["runs"]] == [[r[k] for k in keys] for r in b["runs"]]


def pct(new: float, old: float) -> str:
    """``percent_difference`` of ``new`` against ``old`` as the table writes it."""
    diff = percent_difference(new, old)
    return "n/a" if diff is None else f"{diff:+.1f}%"


def read_result(path: Path) -> dict:
    """A sweep task's ``result.json``.

    Raises:
        ValueError: the file cannot be read or is not a task's result.
    """
    try:
        result = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        raise ValueError(f"{path} cannot be read as JSON ({exc})") from None
    if not isinstance(result, dict) or not {"task", "training", "comparison"} <= result.keys():
        raise ValueError(f"{path} is not a sweep task's result.json")
    return result


def report(rule: dict, capped: dict) -> str:
    """The Markdown table of the two results (``instance_rows`` of each), and their means."""
    cap = rule["task"]["max_steps"]
    a, b = instance_rows(rule), instance_rows(capped)
    if sorted(a) != sorted(b) or any(not same_baseline(a[i], b[i]) for i in a):
        raise ValueError(f"the two results' {BASELINE} runs differ: not one task's comparison")
    lines = [
        f"| instance | steps | stopped by | best step | DPS, stop rule | DPS, capped | DPS, "
        f"{BASELINE} | ADT, stop rule (s) | ADT, capped (s) | ADT, {BASELINE} (s) |",
        "| --- " * 10 + "|",
    ]
    for i in sorted(a):
        t = a[i]["training"]
        steps = t["history"]["steps"]
        by = "the rule" if t["history"]["stopped_early"] else f"the {cap:,}-step cap"
        lines.append(
            f"| {i} | {steps:,} | {by} | {t['best_step']:,} | {a[i]['dps-max.dps']:.4f} | "
            f"{b[i]['dps-max.dps']:.4f} | {a[i][f'{BASELINE}.dps']:.4f} | "
            f"{a[i]['dps-max.adt']:.1f} | {b[i]['dps-max.adt']:.1f} | "
            f"{a[i][f'{BASELINE}.adt']:.1f} |"
        )
    mean = {
        (name, key): statistics.fmean(rows[i][key] for i in rows)
        for name, rows in (("rule", a), ("capped", b))
        for key in ("dps-max.dps", "dps-max.adt", f"{BASELINE}.dps", f"{BASELINE}.adt")
    }
    better = sum(a[i]["dps-max.dps"] > b[i]["dps-max.dps"] for i in a)
    worse = sum(a[i]["dps-max.dps"] < b[i]["dps-max.dps"] for i in a)
    lines += [
        "",
        f"Means over the {len(a)} instances: DPS {mean['rule', 'dps-max.dps']:.4f} under the "
        f"stop rule, {mean['capped', 'dps-max.dps']:.4f} capped "
        f"({pct(mean['rule', 'dps-max.dps'], mean['capped', 'dps-max.dps'])}), "
        f"{mean['rule', f'{BASELINE}.dps']:.4f} for {BASELINE}; ADT "
        f"{mean['rule', 'dps-max.adt']:.1f} s, {mean['capped', 'dps-max.adt']:.1f} s "
        f"({pct(mean['rule', 'dps-max.adt'], mean['capped', 'dps-max.adt'])}) and "
        f"{mean['rule', f'{BASELINE}.adt']:.1f} s. The stop rule's policy has the higher DPS on "
        f"{better} instances, the lower on {worse}, the same on {len(a) - better - worse}.",
    ]
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("rule", type=Path, help="result.json of the task trained to the rule")
    parser.add_argument("capped", type=Path, help="result.json of the same task, capped")
    parser.add_argument("--out", type=Path, required=True, help="the Markdown file to write")
    args = parser.parse_args(argv)
    if not args.out.parent.is_dir():
        print(f"stop_rule: error: {args.out.parent} is not a folder", file=sys.stderr)
        return 2
    try:
        text = report(read_result(args.rule), read_result(args.capped))
    except ValueError as exc:
        print(f"stop_rule: error: {exc}", file=sys.stderr)
        return 2
    atomic_write(args.out, lambda f: f.write(text.encode()))
    sys.stdout.write(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
