"""The sweep: the same result files on both executors, resumption after a kill, the report."""

import json
import signal
import subprocess
import sys
from pathlib import Path

import pytest
from child_process import default_signals, wait_until

from csweep_mj.cli import main

TINY = [
    "--events",
    "periodic,binomial",
    "--rho-rule",
    "auto,observed",
    "--bounds",
    "1",
    "--instances",
    "0,1",
    "--max-steps",
    "400",
    "--eval-interval",
    "200",
    "--eval-duration-s",
    "300",
    "--seeds",
    "0",
    "--steps",
    "500",
    "--workers",
    "1",
]
TASKS = (
    "binomial_b1_telescoping",
    "binomial_b1_telescoping_rho-observed",
    "periodic_b1_telescoping",
    "periodic_b1_telescoping_rho-observed",
)
STARTED_FIRST = ("periodic_b1_telescoping", "periodic_b1_telescoping_rho-observed")
"""The tasks started first (in the order events, bounds, rewards, rho rules)."""
FIRST = STARTED_FIRST[0]


def sweep_cli(*args, **popen):
    return subprocess.Popen(
        [sys.executable, "-m", "csweep_mj.cli", "sweep", *map(str, args)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        preexec_fn=default_signals,
        **popen,
    )


def files(folder: Path) -> dict[str, bytes]:
    return {
        str(p.relative_to(folder)): p.read_bytes() for p in sorted(folder.rglob("*")) if p.is_file()
    }


@pytest.fixture(scope="module")
def unbroken(tmp_path_factory):
    """A tiny sweep run once, uninterrupted, on the local executor, and its report."""
    folder = tmp_path_factory.mktemp("sweep") / "local"
    proc = sweep_cli(*TINY, "--dir", folder)
    _, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err
    for task in TASKS:  # a line per evaluation inside each task, named after it
        assert f"{task}: step 200 |" in err and f"{task}: step 400 |" in err
    report = folder.parent / "report"
    assert main(["sweep", "report", str(folder), "--out", str(report)]) == 0
    return folder, report


def test_a_tiny_sweep_writes_one_result_per_task_and_the_report(unbroken):
    folder, report = unbroken
    assert sorted(p.name for p in folder.iterdir()) == sorted(TASKS)
    for task in TASKS:
        result = json.loads((folder / task / "result.json").read_text())
        assert result["task"]["instances"] == [0, 1]
        assert [one["policy"] for one in result["comparison"]["instances"]] == ["i0.pt", "i1.pt"]
        assert str(folder) not in (folder / task / "result.json").read_text()  # no absolute path
    for task, rule in zip(STARTED_FIRST, ("auto", "observed"), strict=True):
        assert json.loads((folder / task / "task.json").read_text())["rho_rule"] == rule
    rows = json.loads((report / "paper_grid.json").read_text())["rows"]
    assert [(r["events"], r["rho_rule"]) for r in rows] == [
        ("binomial", "auto"),
        ("binomial", "observed"),
        ("periodic", "auto"),
        ("periodic", "observed"),
    ]
    periodic = rows[2]
    assert periodic["paper"] == {"dps-max.dps.adt-greedy": 43.7, "dps-max.adt.adt-greedy": -38.4}
    assert set(periodic["differences"]) >= {"dps-max.dps.adt-greedy", "coverage.dps.adt-greedy"}
    table = (report / "paper_grid.md").read_text()
    assert "| periodic | 1 | telescoping |" in table
    assert "| periodic | 1 | telescoping, rho observed |" in table
    for name in ("figure3_dps.png", "figure3_adt.png"):
        assert (report / name).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_the_ray_executor_writes_the_same_files_as_the_local_one(unbroken, tmp_path):
    pytest.importorskip("ray", reason="Ray is not installed (pip install -e '.[ray]')")
    folder, _ = unbroken
    on_ray = tmp_path / "ray"
    periodic = [*TINY]  # the periodic tasks, under both rho rules
    periodic[periodic.index("periodic,binomial")] = "periodic"
    proc = sweep_cli(*periodic, "--dir", on_ray, "--executor", "ray")
    _, err = proc.communicate(timeout=900)
    assert proc.returncode == 0, err
    assert sorted(p.name for p in on_ray.iterdir()) == sorted(STARTED_FIRST)
    local = {name: data for name, data in files(folder).items() if name.startswith("periodic")}
    assert files(on_ray) == local


def test_a_killed_sweep_rerun_gives_the_same_report_as_an_unbroken_one(unbroken, tmp_path):
    folder, report = unbroken
    broken = tmp_path / "broken"
    proc = sweep_cli(*TINY, "--dir", broken)
    resume = broken / FIRST / "i0.pt.resume"  # the first task's training, midway
    try:
        wait_until(resume.exists, timeout_s=600, what="the first task's first checkpoint")
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
    assert not (broken / FIRST / "result.json").exists()
    rerun = sweep_cli(*TINY, "--dir", broken)
    _, err = rerun.communicate(timeout=600)
    assert rerun.returncode == 0, err
    assert "4 tasks, 0 done, 4 to run" in err
    again = tmp_path / "report"
    assert main(["sweep", "report", str(broken), "--out", str(again)]) == 0
    for name in ("paper_grid.json", "paper_grid.md"):
        assert (again / name).read_bytes() == (report / name).read_bytes()
    assert files(broken) == files(folder)


def test_a_finished_sweep_rerun_runs_nothing(unbroken):
    folder, _ = unbroken
    before = files(folder)
    proc = sweep_cli(*TINY, "--dir", folder)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 0, err
    assert "4 tasks, 4 done, 0 to run" in err
    assert files(folder) == before


def test_a_rerun_with_other_settings_is_refused_in_one_line(tmp_path):
    folder = tmp_path / "s"
    (folder / TASKS[1]).mkdir(parents=True)
    (folder / TASKS[1] / "task.json").write_text('{"max_steps": 1}\n')
    proc = sweep_cli(*TINY, "--dir", folder)
    _, err = proc.communicate(timeout=120)
    assert proc.returncode == 2 and err.count("\n") == 1 and "other settings" in err
    assert not (folder / TASKS[0]).exists()  # refused before any task ran


def test_a_report_of_a_folder_without_results_is_one_line(tmp_path, capsys):
    assert main(["sweep", "report", str(tmp_path), "--out", str(tmp_path / "r")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no finished task" in err


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs (a zombie, dead but not yet reaped, does not)."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False
    return "\nState:\tZ" not in status


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="the parent-death signal")
def test_a_killed_sweeps_workers_die_with_it_and_free_their_task_folders(tmp_path):
    from csweep_mj.core.files import exclusive_lock

    broken = tmp_path / "orphans"
    long = [*TINY[: TINY.index("--max-steps")], "--max-steps", "1000000",
            *TINY[TINY.index("--eval-interval"): TINY.index("--workers")], "--workers", "2"]
    proc = sweep_cli(*long, "--dir", broken)
    try:
        resumes = [broken / task / "i0.pt.resume" for task in STARTED_FIRST]
        wait_until(lambda: all(r.exists() for r in resumes), timeout_s=600,
                   what="both tasks training at once")
        children = Path(f"/proc/{proc.pid}/task/{proc.pid}/children").read_text().split()
        assert len(children) >= 2  # the two workers (and the spawn context's helper)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.communicate(timeout=60)
    wait_until(lambda: not any(_alive(int(pid)) for pid in children), timeout_s=60,
               what="the workers' death")
    for task in STARTED_FIRST:  # nothing holds a task any more: a rerun could take it at once
        with exclusive_lock(broken / task / "task.json", "run"):
            pass


def test_figure_3_draws_outliers_on_a_symmetric_log_axis_and_the_rest_linear(tmp_path, monkeypatch):
    from matplotlib import pyplot as plt

    from csweep_mj.experiments import sweep_report

    scales = []
    close = plt.close
    monkeypatch.setattr(plt, "close", lambda fig: (scales.append(fig.axes[0].get_yscale()),
                                                   close(fig)))

    def rows(mean):
        cell = {"mean": mean, "std": 10.0}
        return [{"events": "periodic", "reward": "telescoping", "rho_rule": "auto",
                 "bound": b,
                 "differences": {"dps-max.adt.adt-greedy": cell}} for b in (1, 2)]

    sweep_report.figure(rows(-50.0), "adt", tmp_path / "plain.png")
    sweep_report.figure(rows(30_000.0), "adt", tmp_path / "outliers.png")
    assert scales == ["linear", "symlog"]
    assert (tmp_path / "outliers.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_a_task_folder_written_before_the_rho_rule_existed_still_resumes(tmp_path):
    from csweep_mj.experiments.sweep import SweepTask, run_task

    task = SweepTask(
        events="periodic", bound=1, reward="telescoping", instances=(0,), max_steps=100,
        eval_interval_steps=50, eval_duration_s=100.0, patience=10, train_seed=0, seeds=(0,),
        steps_s=100,
    )
    folder = tmp_path / task.name
    folder.mkdir()
    old = {k: v for k, v in task.settings().items() if k != "rho_rule"}
    (folder / "task.json").write_text(json.dumps(old, indent=1, sort_keys=True) + "\n")
    observed = SweepTask(**{**task.settings(), "rho_rule": "observed",
                            "instances": (0,), "seeds": (0,), "baselines": task.baselines})
    assert observed.name == "periodic_b1_telescoping_rho-observed"
    result = run_task(task, str(tmp_path))
    assert result["task"]["rho_rule"] == "auto"


def test_the_clis_rho_rule_names_are_the_trainers():
    from csweep_mj.agents.r_learning import RHO_RULES
    from csweep_mj.cli import RHO_RULE_NAMES

    assert RHO_RULE_NAMES == RHO_RULES
