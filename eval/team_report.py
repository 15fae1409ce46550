"""The team scaling report (issue 31): team DPS and ADT against the number of robots.

Reads the comparisons ``sh eval/team.sh`` wrote (``eval/team/<events>_b1_n<N>[_<suffix>].json``)
and writes ``eval/team/team_scaling.md`` (a row per events x robots: each strategy's team DPS and
ADT, the mean +- std over instances of each instance's mean over seeds; then, for each DPS-max
comparison, on how many instances it beats team ADT-greedy run on the same seeds) and
``team_scaling.png`` (team DPS against N, one line per strategy, one panel per event kind). With
one robot the partition rule is ADT-greedy itself, and is drawn so. DPS-max comes in two forms:
``dps-max copies`` (the shipped single-robot policy of the instance on every robot, file suffix
``dps-copies``) and ``dps-max team`` (a policy trained for the team, one network and one replay
buffer for both robots, with the team channel; suffix ``dps-team``), the latter also run with
``--team-exclusion`` (``dps-max team excl.``, suffix ``dps-team-exclusion``: each robot's valid
goals leave out the other robots' cells and goals), and a team trained and run with it
(``dps-max team trained excl.``, suffix ``dps-team-trained-exclusion``; not shipped, its
training command in ``eval/team.md``).

Usage (from the repository root)::

    .venv/bin/python eval/team_report.py
"""

from __future__ import annotations

import io
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from csweep_mj.core.files import atomic_write

FOLDER = Path("eval/team")
DPS_MAX_FILES = {
    "dps-copies": "dps-max copies",
    "dps-team": "dps-max team",
    "dps-team-exclusion": "dps-max team excl.",
    "dps-team-trained-exclusion": "dps-max team trained excl.",
}
"""File suffix of a DPS-max comparison, and the strategy it measures."""
STRATEGIES = ("adt-greedy", "adt-partition", "adt-greedy-total", "coverage",
              *DPS_MAX_FILES.values())


def _per_instance(rows: list[dict[str, Any]], agent: str, key: str) -> list[float]:
    by_instance: dict[int, list[float]] = {}
    for row in rows:
        if row["agent"] == agent:
            by_instance.setdefault(row["instance"], []).append(row[key])
    return [statistics.fmean(v) for _, v in sorted(by_instance.items())]


def _comparisons() -> list[tuple[dict[str, Any], str]]:
    """Every comparison found, with the file's suffix ("" for the baselines' comparison)."""
    found = []
    for path in sorted(FOLDER.glob("*_b1_n*.json")):
        suffix = path.stem.split("_", 3)[3] if path.stem.count("_") >= 3 else ""
        found.append((json.loads(path.read_text()), suffix))
    return found


def _strategy(agent: str, suffix: str) -> str:
    """The strategy a comparison's rows of ``agent`` measure. A DPS-max comparison's team
    ADT-greedy rows are the runs of the baselines' comparison again (the same world, seeds and
    rule, so the same numbers), and stand in for them where that comparison is not run yet."""
    return DPS_MAX_FILES[suffix] if suffix and agent == "dps-max" else agent


def table_rows() -> list[dict[str, Any]]:
    """One row per events x robots found: each strategy's DPS and ADT over instances."""
    merged: dict[tuple[str, int], dict[str, Any]] = {}
    for document, suffix in _comparisons():
        world = document["comparison"]["world"]
        robots = int(world.get("robots", 1))
        cells = merged.setdefault((world["events"], robots), {})
        for agent in sorted({row["agent"] for row in document["rows"]}):
            strategy = _strategy(agent, suffix)
            dps = _per_instance(document["rows"], agent, "dps")
            adt = _per_instance(document["rows"], agent, "adt")
            names = [strategy, "adt-partition"] if strategy == "adt-greedy" and robots == 1 else [
                strategy]
            for name in names:
                cells[name] = {
                    "dps": (statistics.fmean(dps), statistics.stdev(dps)),
                    "adt": (statistics.fmean(adt), statistics.stdev(adt)),
                    "instances": len(dps),
                }
    return [{"events": events, "robots": robots, "strategies": cells}
            for (events, robots), cells in sorted(merged.items())]


def dps_max_against_adt_greedy() -> list[dict[str, Any]]:
    """For each DPS-max comparison: on how many instances its team DPS beats team ADT-greedy's,
    both run on the same seeds, and the mean DPS difference."""
    lines = []
    for document, suffix in _comparisons():
        if not suffix:
            continue
        world = document["comparison"]["world"]
        ours = _per_instance(document["rows"], "dps-max", "dps")
        theirs = _per_instance(document["rows"], "adt-greedy", "dps")
        gains = [100.0 * (a - b) / b for a, b in zip(ours, theirs, strict=True)]
        lines.append({
            "strategy": DPS_MAX_FILES[suffix], "events": world["events"],
            "robots": int(world.get("robots", 1)), "instances": len(gains),
            "ahead": sum(g > 0 for g in gains), "dps_gain_pct": statistics.fmean(gains),
            "dps_gain_std_pct": statistics.stdev(gains),
        })
    return sorted(lines, key=lambda r: (r["events"], r["strategy"], r["robots"]))


def markdown(rows: list[dict[str, Any]]) -> str:
    """The table."""
    head = ["events", "robots", *(f"{a} DPS / ADT (s)" for a in STRATEGIES)]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        cells = [row["events"], str(row["robots"])]
        for agent in STRATEGIES:
            one = row["strategies"].get(agent)
            cells.append(
                "-"
                if one is None
                else f"{one['dps'][0]:.4f} +- {one['dps'][1]:.4f} / "
                f"{one['adt'][0]:.0f} +- {one['adt'][1]:.0f}"
            )
        lines.append("| " + " | ".join(cells) + " |")
    duels = dps_max_against_adt_greedy()
    if duels:
        lines += ["", "| DPS-max | events | robots | instances ahead of team ADT-greedy | "
                  "DPS vs team ADT-greedy |", "|---|---|---|---|---|"]
        lines += [f"| {d['strategy']} | {d['events']} | {d['robots']} | {d['ahead']} of "
                  f"{d['instances']} | {d['dps_gain_pct']:+.1f} +- {d['dps_gain_std_pct']:.1f}% |"
                  for d in duels]
    return "\n".join(lines) + "\n"


def figure(rows: list[dict[str, Any]], path: Path) -> None:
    """Team DPS against robots, a panel per event kind."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    kinds = sorted({r["events"] for r in rows})
    fig, axes = plt.subplots(1, len(kinds), figsize=(5 * len(kinds), 3.6), dpi=110, squeeze=False)
    for ax, events in zip(axes[0], kinds, strict=True):
        mine = [r for r in rows if r["events"] == events]
        for agent in STRATEGIES:
            points = [(r["robots"], r["strategies"][agent]["dps"]) for r in mine
                      if agent in r["strategies"]]
            if points:
                ax.errorbar([p[0] for p in points], [p[1][0] for p in points],
                            yerr=[p[1][1] for p in points], marker="o", capsize=3, label=agent)
        ax.set_title(f"{events}, bound 1")
        ax.set_xlabel("robots")
        ax.set_ylabel("team DPS (detections/s)")
        ax.set_xticks(sorted({r["robots"] for r in mine}))
        ax.legend(fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    plt.close(fig)
    atomic_write(path, lambda handle: handle.write(buffer.getvalue()))


def main() -> int:
    """Writes the report from the comparisons found."""
    rows = table_rows()
    if not rows:
        print(f"error: no comparison under {FOLDER} (run sh eval/team.sh first)", file=sys.stderr)
        return 2
    text = markdown(rows)
    atomic_write(FOLDER / "team_scaling.md", lambda handle: handle.write(text.encode()))
    figure(rows, FOLDER / "team_scaling.png")
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
