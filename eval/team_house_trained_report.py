"""A team trained in the house model against copies of the single-robot policy (issue 31).

Reads the runs ``sh eval/team_house_trained.sh`` wrote in the house model
(``eval/team_house/trained/model/<agent>_<x>,<y>,<yaw>_s<seed>.json``, ``csweep house eval
--json``) and writes ``eval/team_house/trained/trained.md``: per cubicle pose, the two agents'
team DPS (mean over seeds), and the mean over poses with the poses each agent is ahead on.

Usage (from the repository root)::

    .venv/bin/python eval/team_house_trained_report.py
"""

from __future__ import annotations

import json
import statistics
import sys
from pathlib import Path

from csweep_mj.core.files import atomic_write

FOLDER = Path("eval/team_house/trained")
AGENTS = ("copies", "team")
"""The runs' name prefixes: two copies of ``house/house_dependent``, and the trained team."""


def team_dps(folder: Path) -> dict[str, dict[str, list[float]]]:
    """Agent -> pose -> the team DPS of each seed's run (in seed order)."""
    found: dict[str, dict[str, list[float]]] = {a: {} for a in AGENTS}
    for path in sorted(folder.glob("*.json")):
        agent, pose, _seed = path.stem.split("_")
        if agent in found:
            found[agent].setdefault(pose, []).append(json.loads(path.read_text())["dps"])
    return found


def table(found: dict[str, dict[str, list[float]]]) -> str:
    """The markdown table of ``team_dps`` output (poses both agents ran)."""
    poses = [p for p in found["copies"] if p in found["team"]]
    lines = [
        "| cubicle pose (x, y, yaw deg) | copies team DPS | trained team DPS |",
        "|---|---|---|",
    ]
    means = {a: [statistics.fmean(found[a][p]) for p in poses] for a in AGENTS}
    for i, pose in enumerate(poses):
        lines.append(f"| ({pose.replace(',', ', ')}) | {means['copies'][i]:.4f} | "
                     f"{means['team'][i]:.4f} |")
    ahead = sum(t > c for t, c in zip(means["team"], means["copies"], strict=True))
    lines.append(f"| mean of {len(poses)} poses | {statistics.fmean(means['copies']):.4f} | "
                 f"{statistics.fmean(means['team']):.4f} (ahead on {ahead}) |")
    return "\n".join(lines) + "\n"


def own_pose_table(folder: Path = FOLDER) -> str:
    """The house's own cubicle pose: the team's runs (``<world>_team_n2_s<seed>.json``) beside
    the copies' of ``eval/team_house.sh`` (``dps-max_n2_s<seed>.json``), per seed."""
    lines = ["| world | copies team DPS (seeds 0, 1, 2) | trained team DPS (seeds 0, 1, 2) |",
             "|---|---|---|"]
    for world, copies in (("physics", folder.parent), ("model", folder.parent / "model")):
        runs = [
            [json.loads(p.read_text())["dps"] for p in sorted(f.glob(pattern))]
            for f, pattern in ((copies, "dps-max_n2_s*.json"), (folder, f"{world}_team_n2_s*.json"))
        ]
        if all(runs):
            cells = [
                f"{statistics.fmean(r):.4f} ({', '.join(f'{v:.4f}' for v in r)})" for r in runs
            ]
            lines.append(f"| {world} | {cells[0]} | {cells[1]} |")
    return "\n".join(lines) + "\n"


def main() -> int:
    found = team_dps(FOLDER / "model")
    if not found["copies"] or not found["team"]:
        print(f"no runs of both agents in {FOLDER / 'model'}: run sh eval/team_house_trained.sh",
              file=sys.stderr)
        return 2
    text = (
        "# A team trained in the house model against copies (the model, 1,200 s, noise on)\n\n"
        "Written by `.venv/bin/python eval/team_house_trained_report.py` from the runs of "
        "`sh eval/team_house_trained.sh`; each figure is the mean over seeds 0 to 2.\n\n"
        + table(found)
        + "\nAt the house's own cubicle pose (-7.5, 7.5, 0 deg), seeds 0 to 2, 1,800 s, no noise "
        "(the copies' runs are `eval/team_house.sh`'s):\n\n"
        + own_pose_table()
    )
    atomic_write(FOLDER / "trained.md", lambda handle: handle.write(text.encode()))
    print(text, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
