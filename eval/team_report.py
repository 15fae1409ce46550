"""The team scaling report (issue 31): team DPS and ADT against the number of robots.

Reads the comparisons ``sh eval/team.sh`` wrote (``eval/team/<events>_b1_n<N>.json``) and writes
``eval/team/team_scaling.md`` (a row per events x robots: each strategy's team DPS and ADT, the
mean +- std over instances of each instance's mean over seeds) and ``team_scaling.png`` (team
DPS against N, one line per strategy, one panel per event kind). With one robot the partition
rule is ADT-greedy itself, and is drawn so.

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
STRATEGIES = ("adt-greedy", "adt-partition", "adt-greedy-total", "coverage")


def _per_instance(rows: list[dict[str, Any]], agent: str, key: str) -> list[float]:
    by_instance: dict[int, list[float]] = {}
    for row in rows:
        if row["agent"] == agent:
            by_instance.setdefault(row["instance"], []).append(row[key])
    return [statistics.fmean(v) for _, v in sorted(by_instance.items())]


def table_rows() -> list[dict[str, Any]]:
    """One row per comparison found: events, robots, and each strategy's DPS and ADT."""
    rows = []
    for path in sorted(FOLDER.glob("*_b1_n*.json")):
        document = json.loads(path.read_text())
        world = document["comparison"]["world"]
        robots = int(world.get("robots", 1))
        cells: dict[str, Any] = {}
        for agent in STRATEGIES:
            source = "adt-greedy" if agent == "adt-partition" and robots == 1 else agent
            dps = _per_instance(document["rows"], source, "dps")
            adt = _per_instance(document["rows"], source, "adt")
            if dps:
                cells[agent] = {
                    "dps": (statistics.fmean(dps), statistics.stdev(dps)),
                    "adt": (statistics.fmean(adt), statistics.stdev(adt)),
                    "instances": len(dps),
                }
        rows.append({"events": world["events"], "robots": robots, "strategies": cells})
    return sorted(rows, key=lambda r: (r["events"], r["robots"]))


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
