"""The house half of the team report (issue 31): team DPS and ADT against robots, under physics.

Reads the runs ``sh eval/team_house.sh`` wrote (``eval/team_house/<agent>_n<N>_s<seed>.json``,
``csweep house eval --json``; the agent is the name's first part) and writes
``eval/team_house/team_house.md`` (a row per agent x robots: team DPS and ADT as mean +- std
over seeds, then each run's failed drives, obstacle collisions, contacts between robots, yields
and blocks, summed over seeds) and
``team_house_scaling.png`` (team DPS against robots, one line per agent), and where
``eval/team_house/model/`` holds the same runs in the house model, a table of the model's team
DPS beside physics'.

Usage (from the repository root)::

    .venv/bin/python eval/team_house_report.py
"""

from __future__ import annotations

import io
import json
import statistics
import sys
from pathlib import Path
from typing import Any

from csweep_mj.core.files import atomic_write

FOLDER = Path("eval/team_house")
AGENTS = ("adt-greedy", "coverage", "dps-max")
"""In the table's order (the runs' file names start so): dps-max is copies of the shipped
single-robot house policy, one per robot."""
LABELS = {"dps-max": "dps-max copies"}


def _mean_std(values: list[float]) -> tuple[float, float]:
    return statistics.fmean(values), statistics.stdev(values) if len(values) > 1 else 0.0


def table_rows(folder: Path = FOLDER) -> list[dict[str, Any]]:
    """One row per agent x robots found in ``folder``."""
    runs: dict[tuple[str, int], list[dict[str, Any]]] = {}
    for path in sorted(folder.glob("*_n*_s*.json")):
        run = json.loads(path.read_text())
        agent = path.name.split("_n")[0]
        runs.setdefault((agent, int(run.get("robots", 1))), []).append(run)
    rows = []
    for (agent, robots), found in sorted(runs.items(), key=lambda kv: (AGENTS.index(kv[0][0]),
                                                                       kv[0][1])):
        rows.append({
            "agent": agent,
            "robots": robots,
            "seeds": len(found),
            "dps": _mean_std([r["dps"] for r in found]),
            "adt": _mean_std([r["adt"] for r in found]),
            "failures": sum(r["failures"] for r in found),
            "collisions": sum(r["collisions"] for r in found),
            "robot_contacts": sum(r.get("robot_contacts", 0) for r in found),
            "yields": sum(r.get("yields", 0) for r in found),
            "blocks": sum(r.get("blocks", 0) for r in found),
        })
    return rows


def markdown(rows: list[dict[str, Any]]) -> str:
    """The table."""
    head = ["agent", "robots", "seeds", "team DPS", "team ADT (s)", "failed drives",
            "obstacle collisions", "robot contacts", "yields", "blocks"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        lines.append(
            f"| {r['agent']} | {r['robots']} | {r['seeds']} | {r['dps'][0]:.4f} +- "
            f"{r['dps'][1]:.4f} | {r['adt'][0]:.0f} +- {r['adt'][1]:.0f} | {r['failures']} | "
            f"{r['collisions']} | {r['robot_contacts']} | {r['yields']} | {r['blocks']} |"
        )
    return "\n".join(lines) + "\n"


def model_markdown(physics: list[dict[str, Any]], model: list[dict[str, Any]]) -> str:
    """The house model against physics: team DPS of the same runs in each."""
    under = {(r["agent"], r["robots"]): r for r in physics}
    lines = ["| agent | robots | seeds | team DPS, model | team DPS, physics |"]
    lines.append("|---|---|---|---|---|")
    for r in model:
        p = under.get((r["agent"], r["robots"]))
        shown = "-" if p is None else f"{p['dps'][0]:.4f} +- {p['dps'][1]:.4f}"
        lines.append(
            f"| {r['agent']} | {r['robots']} | {r['seeds']} | {r['dps'][0]:.4f} +- "
            f"{r['dps'][1]:.4f} | {shown} |"
        )
    return "\n".join(lines) + "\n"


def figure(rows: list[dict[str, Any]], path: Path) -> None:
    """Team DPS against robots, a line per agent."""
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib import pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.6), dpi=110)
    for agent in AGENTS:
        mine = [r for r in rows if r["agent"] == agent]
        if mine:
            label = LABELS.get(agent, agent)
            ax.errorbar([r["robots"] for r in mine], [r["dps"][0] for r in mine],
                        yerr=[r["dps"][1] for r in mine], marker="o", capsize=3, label=label)
    ax.set_title("house_default under physics")
    ax.set_xlabel("robots")
    ax.set_ylabel("team DPS (detections/s)")
    ax.set_xticks(sorted({r["robots"] for r in rows}))
    ax.legend(fontsize=8)
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    plt.close(fig)
    atomic_write(path, lambda handle: handle.write(buffer.getvalue()))


def main() -> int:
    """Writes the report from the runs found."""
    rows = table_rows()
    if not rows:
        print(f"error: no run under {FOLDER} (run sh eval/team_house.sh first)", file=sys.stderr)
        return 2
    text = markdown(rows)
    model = table_rows(FOLDER / "model")
    if model:
        text += "\nThe same runs in the house model (`--world model`):\n\n"
        text += model_markdown(rows, model)
    atomic_write(FOLDER / "team_house.md", lambda handle: handle.write(text.encode()))
    figure(rows, FOLDER / "team_house_scaling.png")
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
