"""eval/stop_rule.py: the paired table of a task trained to the paper's stop rule and capped."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
SCRIPT = ROOT / "eval" / "stop_rule.py"
SWEEP = ROOT / "eval" / "paper_grid" / "sweep"


def run(*args):
    return subprocess.run([sys.executable, str(SCRIPT), *map(str, args)], capture_output=True,
                          text=True, check=False)


def test_a_result_against_itself_is_level_on_every_instance_and_names_its_cap(tmp_path):
    result = SWEEP / "periodic_b1_telescoping" / "result.json"
    out = tmp_path / "stop_rule.md"
    done = run(result, result, "--out", out)
    assert done.returncode == 0, done.stderr
    text = out.read_text()
    assert text == done.stdout
    rows = [line for line in text.splitlines() if line.startswith("| ") and "---" not in line]
    assert len(rows) == 9 and all("the 200,000-step cap" in row for row in rows[1:])
    assert "0.1061 capped (+0.0%)" in text and "the same on 8." in text


def test_results_of_two_tasks_are_refused_in_one_line_and_nothing_is_written(tmp_path):
    out = tmp_path / "stop_rule.md"
    done = run(SWEEP / "periodic_b1_telescoping" / "result.json",
               SWEEP / "binomial_b1_telescoping" / "result.json", "--out", out)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "adt-greedy runs differ" in done.stderr and not out.exists()


def test_a_file_that_is_not_a_task_result_is_named_in_one_line(tmp_path):
    out = tmp_path / "stop_rule.md"
    for text in ("{not json", '{"rows": []}'):
        bad = tmp_path / "result.json"
        bad.write_text(text)
        done = run(bad, SWEEP / "periodic_b1_telescoping" / "result.json", "--out", out)
        assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
        assert str(bad) in done.stderr and "Traceback" not in done.stderr and not out.exists()
