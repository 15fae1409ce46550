"""The report of a sweep (``experiments.sweep``): the paper's Figure 3 and its table.

``paper_grid.json`` holds one row per events x bound x reward x rho rule: the mean +- standard
deviation over instances of DPS-max's percentage differences in DPS and ADT against each
baseline, the coverage patrol's against ADT-greedy, and the paper's figure where its text states
one.
``paper_grid.md`` is that table; ``figure3_dps.png`` and ``figure3_adt.png`` draw it as the
paper's Figure 3 does (bars by bound, one series per event kind, standard-deviation error bars).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

from csweep_mj.core.files import atomic_write
from csweep_mj.core.gridworld import GridWorldSpec
from csweep_mj.experiments.grid_compare import Comparison, summarise
from csweep_mj.experiments.sweep import RESULT_FORMAT, SweepError, task_settings

PAPER = {
    ("periodic", 1, "dps-max", "dps"): 43.7,
    ("periodic", 1, "dps-max", "adt"): -38.4,
    ("binomial", 1, "coverage", "dps"): -65.8,
    ("binomial", 1, "coverage", "adt"): 266.7,
}
"""The percentage differences against ADT-greedy that the paper's text states (section V-B)."""


def read_results(directory: str | Path) -> list[dict[str, Any]]:
    """Every task result under ``directory``, ordered by events, bound, reward and rho rule.

    Raises:
        SweepError: no result, or a file that is not a task result.
    """
    results = []
    for path in sorted(Path(directory).glob("*/result.json")):
        try:
            result = json.loads(path.read_text())
        except (OSError, ValueError) as exc:
            raise SweepError(f"{path} cannot be read ({exc})") from None
        if not isinstance(result, dict) or result.get("format") != RESULT_FORMAT:
            raise SweepError(f"{path} is not a sweep task result")
        result["task"] = task_settings(result["task"])
        results.append(result)
    if not results:
        raise SweepError(f"{directory} holds no finished task (no */result.json)")
    return sorted(results, key=lambda r: tuple(r["task"][k] for k in ROW_ORDER))


ROW_ORDER = ("events", "bound", "reward", "rho_rule")
"""The report's rows are ordered by these task settings."""
SERIES_KEYS = ("events", "reward", "rho_rule")
"""Each figure series is one value of these (its bars are the bounds)."""


def _coverage_overall(document: dict[str, Any]) -> dict[str, Any]:
    """The coverage patrol against ADT-greedy, from the runs of a DPS-max comparison."""
    raw = document["comparison"]
    world = raw["world"]
    comparison = Comparison(
        world=GridWorldSpec(events=world["events"], bound=world["bound"]),
        agent="coverage",
        policies=tuple(None for _ in raw["instances"]),
        baselines=("adt-greedy",),
        instances=tuple(raw["instances"]),
        seeds=tuple(raw["seeds"]),
        steps_s=raw["steps_s"],
    )
    return summarise(comparison, document["rows"])["overall"]


def report_rows(results: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """One row per task: its settings, and each difference's mean, std and the paper's value."""
    rows = []
    for result in results:
        task, document = result["task"], result["comparison"]
        overall = document["overall"]
        cells: dict[str, Any] = {}
        for base in task["baselines"]:
            if base == "coverage":
                continue
            for metric in ("dps", "adt"):
                cells[f"dps-max.{metric}.{base}"] = overall[f"{metric}_diff_pct.{base}"]
        if "coverage" in task["baselines"] and "adt-greedy" in task["baselines"]:
            for metric, cell in (
                ("dps", "dps_diff_pct.adt-greedy"),
                ("adt", "adt_diff_pct.adt-greedy"),
            ):
                cells[f"coverage.{metric}.adt-greedy"] = _coverage_overall(document)[cell]
        paper = {
            f"{agent}.{metric}.adt-greedy": value
            for (events, bound, agent, metric), value in PAPER.items()
            if events == task["events"] and bound == task["bound"]
        }
        steps = [t["best_step"] for t in result["training"]]
        rows.append(
            {
                "events": task["events"],
                "bound": task["bound"],
                "reward": task["reward"],
                "rho_rule": task["rho_rule"],
                "instances": len(task["instances"]),
                "max_steps": task["max_steps"],
                "best_steps": steps,
                "differences": cells,
                "paper": paper,
            }
        )
    return rows


def _pm(cell: dict[str, Any] | None) -> str:
    if cell is None or cell["mean"] is None:
        return "-"
    std = "" if cell["std"] is None else f" +- {cell['std']:.1f}"
    return f"{cell['mean']:+.1f}{std}%"


COLUMNS = (
    ("dps-max.dps.adt-greedy", "DPS-max DPS vs adt-greedy"),
    ("dps-max.adt.adt-greedy", "DPS-max ADT vs adt-greedy"),
    ("dps-max.dps.adt-greedy-total", "DPS vs adt-greedy-total"),
    ("dps-max.adt.adt-greedy-total", "ADT vs adt-greedy-total"),
    ("coverage.dps.adt-greedy", "coverage DPS vs adt-greedy"),
    ("coverage.adt.adt-greedy", "coverage ADT vs adt-greedy"),
)


def _reward_label(row: dict[str, Any]) -> str:
    """The reward, with the rho rule when it is not the reward's own (``auto``)."""
    rule = row["rho_rule"]
    return row["reward"] if rule == "auto" else f"{row['reward']}, rho {rule}"


def markdown(rows: list[dict[str, Any]]) -> str:
    """The report's table: a row per events x bound x reward (x rho rule, beside the reward)."""
    head = ["events", "bound", "reward", *(title for _, title in COLUMNS), "paper", "steps"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for row in rows:
        paper = (
            ", ".join(
                f"{k.split('.')[0]} {k.split('.')[1].upper()} {v:+.1f}%"
                for k, v in row["paper"].items()
            )
            or "-"
        )
        best = row["best_steps"]
        steps = f"best at {min(best):,}-{max(best):,} of cap {row['max_steps']:,}"
        cells = [row["events"], str(row["bound"]), _reward_label(row)]
        cells += [_pm(row["differences"].get(key)) for key, _ in COLUMNS]
        lines.append("| " + " | ".join([*cells, paper, steps]) + " |")
    lines += [
        "",
        "Mean +- standard deviation over instances of the percentage differences against each "
        "baseline (each instance: the mean over the run seeds), the paper's metrics (ADT over "
        "every event since the start). 'steps': where the kept (best-evaluation) weights of "
        "the instances were found, and the training-step cap.",
    ]
    return "\n".join(lines) + "\n"


SYMLOG_ABOVE_PCT = 1_000.0
"""A panel whose bars (with their error bars) reach beyond this many percent is drawn on a
symmetric-log axis, so that every bar reads beside the outliers."""
SYMLOG_LINEAR_PCT = 100
"""The symmetric-log axis is linear within this many percent of 0."""


def figure(rows: list[dict[str, Any]], metric: str, path: Path) -> None:
    """Draws the paper's Figure 3 panel for ``metric`` ("dps" or "adt") into the PNG ``path``."""
    import matplotlib

    matplotlib.use("Agg")
    import io

    from matplotlib import pyplot as plt

    # The paper's reward first, so its series keep their colours when other rewards join.
    series = sorted(
        {tuple(r[k] for k in SERIES_KEYS) for r in rows},
        key=lambda s: (s[1] != "telescoping", s[1], s[2] != "auto", s[2], s[0]),
    )
    bounds = sorted({r["bound"] for r in rows})
    width = 0.8 / max(1, len(series))
    fig, ax = plt.subplots(figsize=(7, 4), dpi=120)
    reach = 0.0
    for k, one in enumerate(series):
        xs, means, stds = [], [], []
        for row in rows:
            cell = row["differences"].get(f"dps-max.{metric}.adt-greedy")
            mine = tuple(row[key] for key in SERIES_KEYS) == one
            if mine and cell is not None and cell["mean"] is not None:
                xs.append(bounds.index(row["bound"]) + (k - (len(series) - 1) / 2) * width)
                means.append(cell["mean"])
                stds.append(cell["std"] or 0.0)
        named = dict(zip(SERIES_KEYS, one, strict=True))
        only_events = len({s[1:] for s in series}) == 1
        label = one[0] if only_events else f"{one[0]}, {_reward_label(named)}"
        ax.bar(xs, means, width, yerr=stds, capsize=3, label=label)
        reach = max([reach, *(abs(m) + s for m, s in zip(means, stds, strict=True))])
    ax.axhline(0.0, color="black", linewidth=0.8)
    ax.set_xticks(range(len(bounds)), [str(b) for b in bounds])
    ax.set_xlabel("bound on events per cell")
    ylabel = f"average % difference in {metric.upper()}"
    if reach > SYMLOG_ABOVE_PCT:  # outliers would flatten every other bar on a linear axis
        ax.set_yscale("symlog", linthresh=SYMLOG_LINEAR_PCT)
        ylabel += f"\n(linear within +-{SYMLOG_LINEAR_PCT}%, logarithmic beyond)"
    ax.set_ylabel(ylabel)
    ax.set_title(f"DPS-max against ADT-greedy: {metric.upper()}")
    ax.legend()
    fig.tight_layout()
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png", metadata={"Software": None})
    plt.close(fig)
    atomic_write(path, lambda handle: handle.write(buffer.getvalue()))


def write_report(directory: str | Path, out_dir: str | Path) -> dict[str, Path]:
    """Writes ``paper_grid.json``, ``paper_grid.md`` and both figures in ``out_dir``.

    Returns:
        Their paths by name.
    """
    out = Path(out_dir)
    rows = report_rows(read_results(directory))
    paths = {
        name: out / name
        for name in ("paper_grid.json", "paper_grid.md", "figure3_dps.png", "figure3_adt.png")
    }
    text = json.dumps({"rows": rows}, indent=1, sort_keys=True) + "\n"
    atomic_write(paths["paper_grid.json"], lambda handle: handle.write(text.encode()))
    table = markdown(rows)
    atomic_write(paths["paper_grid.md"], lambda handle: handle.write(table.encode()))
    figure(rows, "dps", paths["figure3_dps.png"])
    figure(rows, "adt", paths["figure3_adt.png"])
    return paths
