"""The figures that the reports quote are the figures of the results they name."""

import json
import re
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
GRID_COMPARE = ROOT / "eval" / "grid_compare"
COLUMNS = (
    "dps_diff_pct.adt-greedy",
    "adt_diff_pct.adt-greedy",
    "dps_diff_pct.adt-greedy-total",
    "adt_diff_pct.adt-greedy-total",
)


def _summary_rows() -> list[tuple[str, str, list[str]]]:
    """(experiment, table file, its four quoted figures) of the grid comparisons' summary."""
    rows = []
    for line in (GRID_COMPARE / "README.md").read_text().splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        table = re.fullmatch(r"`([\w.-]+\.md)`", cells[1]) if len(cells) == 7 else None
        if table:
            rows.append((cells[0], table.group(1), [c.strip("*") for c in cells[2:6]]))
    return rows


def _quoted(summary: dict) -> str:
    """A result's mean (and spread over instances) as the report writes it."""
    if summary["std"] is None:
        return f"{summary['mean']:+.1f}%"
    return f"{summary['mean']:+.1f} +- {summary['std']:.1f}%"


def test_the_summary_quotes_every_comparison_table():
    tables = {row[1] for row in _summary_rows()}
    assert tables == {p.with_suffix(".md").name for p in GRID_COMPARE.glob("*.json")}


@pytest.mark.parametrize("experiment, table, figures", _summary_rows())
def test_each_summary_row_quotes_its_own_results(experiment, table, figures):
    result = json.loads((GRID_COMPARE / table).with_suffix(".json").read_text())
    assert figures == [_quoted(result["overall"][column]) for column in COLUMNS]
    if "person" in experiment:  # the row says which policy it is: with the channel or without
        person_channel = result["comparison"]["world"]["person_channel"]
        assert ("with the channel" in experiment) == person_channel
        assert ("no person channel" in experiment) == (not person_channel)


def _team_table(path: Path) -> dict[tuple[str, str], list[str]]:
    """The rows ``| events | robots | DPS / ADT ... |`` of a team table, by (events, robots)."""
    rows = {}
    for line in path.read_text().splitlines():
        cells = [c.strip().strip("*") for c in line.strip().strip("|").split("|")]
        if len(cells) >= 8 and cells[0] in ("binomial", "periodic") and cells[1].isdigit():
            rows[(cells[0], cells[1])] = cells[2:]
    return rows


def test_the_team_report_quotes_the_team_comparisons():
    """eval/team.md's table of every comparison is eval/team/team_scaling.md's (the means; the
    report's columns past eval/team.md's, the --team-exclusion runs, are quoted in the text)."""
    written = _team_table(ROOT / "eval" / "team" / "team_scaling.md")
    quoted = _team_table(ROOT / "eval" / "team.md")
    assert quoted.keys() == written.keys() and len(quoted) == 8
    for key, cells in quoted.items():
        for mine, theirs in zip(cells, written[key][: len(cells)], strict=True):
            if mine.startswith("(="):  # one robot's partition rule is ADT-greedy itself
                assert theirs == written[key][0]
                continue
            means = [part.split(" +- ")[0] for part in theirs.split(" / ")]
            assert mine == " / ".join(means), (key, mine, theirs)


def _paper_grid_table() -> dict[str, list[str]]:
    """eval/paper_grid/README.md's table: task label -> its first three quoted figures."""
    rows = {}
    for line in (ROOT / "eval" / "paper_grid" / "README.md").read_text().splitlines():
        cells = [c.strip().strip("*") for c in line.strip().strip("|").split("|")]
        if len(cells) == 5 and re.fullmatch(r"(periodic|binomial), bound \d.*", cells[0]):
            rows[cells[0]] = cells[1:4]
    return rows


def test_the_paper_grid_summary_quotes_every_task_of_its_report():
    report = json.loads((ROOT / "eval" / "paper_grid" / "paper_grid.json").read_text())
    expected = {}
    for row in report["rows"]:
        label = ", ".join(
            [f"{row['events']}, bound {row['bound']}"]
            + ([row["reward"]] if row["reward"] != "telescoping" else [])
            + ([f"rho {row['rho_rule']}"] if row["rho_rule"] != "auto" else [])
        )
        d = row["differences"]
        expected[label] = [
            _quoted(d[key])
            for key in ("dps-max.dps.adt-greedy", "dps-max.adt.adt-greedy",
                        "dps-max.dps.adt-greedy-total")
        ]
    assert _paper_grid_table() == expected
