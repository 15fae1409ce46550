"""The csweep command: JSON output, determinism, and one-line errors for bad input."""

import json
import subprocess
import sys

import pytest

from csweep_mj.cli import main
from csweep_mj.paths import POLICIES_DIR

EVAL = ["grid", "eval", "--agent", "adt-greedy", "--events", "binomial", "--bound", "1",
        "--instance", "0", "--seed", "0", "--steps", "3000", "--warmup", "300", "--json"]
KEYS = {"agent", "events", "bound", "instance", "seed", "dps", "adt", "dps_upper_bound",
        "events_total", "detections", "sim_time_s", "decisions"}


def run_cli(args):
    return subprocess.run([sys.executable, "-m", "csweep_mj.cli", *args],
                          capture_output=True, text=True, check=False)


def test_grid_eval_json_has_the_keys_and_is_byte_for_byte_repeatable():
    first, second = run_cli(EVAL), run_cli(EVAL)
    assert first.returncode == 0, first.stderr
    assert first.stdout == second.stdout
    result = json.loads(first.stdout)
    assert result.keys() >= KEYS
    assert result["sim_time_s"] == 3000 and 0 < result["dps"] <= result["dps_upper_bound"]


def test_unbounded_events_print_null_bound(capsys):
    assert main([*EVAL[:7], "inf", *EVAL[8:]]) == 0
    assert json.loads(capsys.readouterr().out)["bound"] is None


@pytest.mark.parametrize(
    ("change", "fragment"),
    [
        ({"--agent": "oracle"}, "unknown agent"),
        ({"--events": "poisson"}, "invalid choice"),
        ({"--bound": "0"}, "at least 1"),
        ({"--steps": "0"}, "positive integer"),
        ({"--instance": "one"}, "not an integer"),
        ({"--warmup": "-5"}, "non-negative"),
    ],
)
def test_bad_flags_give_one_line_and_exit_2(change, fragment, capsys):
    args = list(EVAL)
    for flag, value in change.items():
        args[args.index(flag) + 1] = value
    with pytest.raises(SystemExit) as exc:
        code = main(args)
        raise SystemExit(code)
    assert exc.value.code == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and fragment in err and "Traceback" not in err


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("#####\n#..#\n#####\n", "ragged row"),
        ("####\n####\n", "no free cell"),
        ("#####\n#.#.#\n#####\n", "unreachable"),
    ],
)
def test_bad_map_files_give_one_line_and_exit_2(tmp_path, text, fragment):
    path = tmp_path / "map.txt"
    path.write_text(text)
    done = run_cli([*EVAL, "--map", str(path)])
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.count("\n") == 1 and fragment in done.stderr


def test_missing_map_file_gives_one_line(tmp_path):
    done = run_cli([*EVAL, "--map", str(tmp_path / "nope.txt")])
    assert done.returncode == 2 and done.stderr.count("\n") == 1 and "cannot read" in done.stderr


def test_training_refuses_to_overwrite_a_finished_policy(tmp_path):
    finished = tmp_path / "done.pt"
    finished.write_bytes(b"a policy someone trained")
    done = run_cli(["grid", "train", "--events", "periodic", "--bound", "1", "--instance", "0",
                    "--out", str(finished), "--max-steps", "50"])
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "finished policy" in done.stderr
    assert finished.read_bytes() == b"a policy someone trained"


COMPARE = ["grid", "compare", "--events", "periodic", "--bound", "1", "--seeds", "0,1",
           "--steps", "400", "--warmup", "100", "--json"]
SHIPPED = POLICIES_DIR / "grid" / "periodic_b1_i0.pt"


@pytest.fixture
def torch_threads_kept():
    """The CLI sets torch's process-wide thread count; give the rest of the suite its own back."""
    import torch

    threads = torch.get_num_threads()
    yield
    torch.set_num_threads(threads)


@pytest.mark.usefixtures("torch_threads_kept")
def test_compare_over_instances_averages_the_per_instance_means(tmp_path, capsys):
    for instance in (0, 3):  # the instance-0 policy fits every instance of its map
        (tmp_path / f"p{instance}.pt").write_bytes(SHIPPED.read_bytes())
    table = tmp_path / "table.md"
    group = [*COMPARE, "--instance", "0,3", "--policy", str(tmp_path / "p{instance}.pt"),
             "--markdown", str(table)]
    assert main([*group, "--workers", "2"]) == 0
    summary = json.loads(capsys.readouterr().out)
    per_instance = summary["instances"]
    assert [one["instance"] for one in per_instance] == [0, 3]
    for base in ("adt-greedy", "adt-greedy-total"):
        for one in per_instance:
            assert len(one["runs"]) == 2
            runs_mean = sum(r[f"dps_diff_pct.{base}"] for r in one["runs"]) / 2
            assert one[f"mean_dps_diff_pct.{base}"] == pytest.approx(runs_mean)
        means = [one[f"mean_dps_diff_pct.{base}"] for one in per_instance]
        overall = summary["overall"][f"dps_diff_pct.{base}"]
        assert overall["mean"] == pytest.approx(sum(means) / 2)
        assert overall["std"] == pytest.approx(abs(means[0] - means[1]) / 2**0.5)
    assert "+-" in table.read_text() and "adt-greedy-total" in table.read_text()
    # Each instance alone, and in one process, gives the same figures as inside the group.
    assert main([*COMPARE, "--instance", "3", "--policy", str(tmp_path / "p3.pt"),
                 "--workers", "1"]) == 0
    alone = json.loads(capsys.readouterr().out)
    assert alone["instances"][0]["runs"] == per_instance[1]["runs"]


def test_compare_of_a_baseline_against_a_baseline_that_detects_nothing_says_so(capsys):
    """Coverage against the random agent on a tiny window: no division by zero, no traceback."""
    args = ["grid", "compare", "--agent", "coverage", "--baselines", "adt-greedy,random",
            "--events", "periodic", "--bound", "1", "--instance", "0", "--seeds", "0",
            "--steps", "2", "--workers", "1", "--json"]
    assert main(args) == 0
    run = json.loads(capsys.readouterr().out)["instances"][0]["runs"][0]
    assert run["random.dps"] == 0 and run["dps_diff_pct.random"] is None


@pytest.mark.usefixtures("torch_threads_kept")
def test_compare_over_instances_needs_a_policy_pattern(capsys):
    assert main([*COMPARE, "--instance", "0,1", "--policy", str(SHIPPED)]) == 2
    assert "{instance}" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args",
    [
        [*COMPARE[:-1], "--instance", "0", "--policy", "p{x}.pt"],
        ["grid", "train", "--events", "periodic", "--bound", "1", "--instance", "0",
         "--out", "p{x}.pt", "--max-steps", "50"],
    ],
)
def test_an_unknown_placeholder_in_a_policy_path_gives_one_line_and_exit_2(args):
    done = run_cli(args)
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "placeholders" in done.stderr


@pytest.mark.parametrize("warmup", ["0", "300"])
def test_adt_and_dps_recomputed_from_a_trace_file_equal_the_json(tmp_path, capsys, warmup):
    trace_path = tmp_path / "run.jsonl"
    args = [*EVAL[:-3], "--warmup", warmup, "--json", "--trace", str(trace_path)]
    assert main(args) == 0
    result = json.loads(capsys.readouterr().out)
    lines = [json.loads(line) for line in trace_path.read_text().splitlines()]
    run = lines[0]
    events = [line for line in lines if line["type"] == "event"]
    decisions = [line for line in lines if line["type"] == "decision"]
    start, end = run["start_s"], run["end_s"]
    assert end - start == result["sim_time_s"] == 3000
    # The paper's formulas (section II-A), by hand: every event not closed before the window.
    counted = [e for e in events if e["detected_s"] is None or e["detected_s"] > start]
    delays = [(end if e["detected_s"] is None else e["detected_s"]) - e["occurred_s"]
              for e in counted]
    detected = [e for e in events if e["detected_s"] is not None and e["detected_s"] > start]
    assert len(counted) == result["adt_events"] and len(detected) == result["detections"] > 0
    assert sum(delays) / len(delays) == pytest.approx(result["adt"])
    assert len(detected) / (end - start) == pytest.approx(result["dps"])
    assert sum(d["detections"] for d in decisions) == sum(e["detected_s"] is not None
                                                           for e in events)
    assert [d["t_s"] for d in decisions] == sorted(d["t_s"] for d in decisions)


def test_a_trace_that_is_not_jsonl_is_refused_before_the_run(tmp_path, capsys):
    assert main([*EVAL, "--trace", str(tmp_path / "run.json")]) == 2
    err = capsys.readouterr().err
    assert "must end in .jsonl" in err and len(err.strip().splitlines()) == 1


def test_house_eval_names_the_cubicles_pose_and_prints_its_sources_as_a_table(capsys):
    from csweep_mj.paths import SCENES_DIR

    args = ["house", "eval", "--agent", "coverage", "--scene",
            str(SCENES_DIR / "house_default.xml"), "--duration-s", "5"]
    assert main([*args, "--json"]) == 0
    result = json.loads(capsys.readouterr().out)
    assert result["cubicle"] == [-7.5, 7.5, 0.0]  # the scene's own, with no --cubicle
    assert main([*args, "--cubicle=-4,4,90"]) == 0
    text = capsys.readouterr().out
    assert "cubicle             [-4.0, 4.0, 1.570796]" in text
    assert "\nsources\n  name " in text and "{'name'" not in text
    assert "  event_source_desk   -4.85  4  " in text  # the desk's source moved with it


def test_every_option_has_a_help_line_and_the_help_shows_its_default():
    import argparse

    from csweep_mj.cli import build_parser

    parser = build_parser()
    assert "``" not in parser.format_help()
    parsers = [parser]
    for known in parsers:
        for action in known._actions:
            if isinstance(action, argparse._SubParsersAction):
                parsers += action.choices.values()
            elif action.option_strings:
                assert action.help, (known.prog, action.option_strings)
    sweep = next(p for p in parsers if p.prog == "csweep sweep")
    assert "training-step cap (default: 200000)" in sweep.format_help()
    assert "training seed (default: 0)" in sweep.format_help()


@pytest.mark.parametrize("kind", ["scenes", "policies", "routes", "maps"])
def test_list_prints_one_line_for_every_shipped_file_of_a_kind(kind, capsys):
    from csweep_mj.paths import shipped_files

    assert main(["list", kind]) == 0
    lines = capsys.readouterr().out.splitlines()
    names = [line.split()[0] for line in lines]
    assert names == list(shipped_files(kind)) and len(names) >= 2
    if kind == "policies":
        line = lines[names.index("house/house_dependent")]
        assert "house scene house_default" in line and "house_dependent.md" in line
        assert "team" not in line
        team = lines[names.index("grid/periodic_b1_i0_team2")]
        assert "a team of 2 (--robots 2 --team-channel)" in team


def test_a_shipped_name_stands_for_its_file_and_an_existing_path_wins(tmp_path, monkeypatch):
    from csweep_mj.cli import build_parser
    from csweep_mj.paths import POLICIES_DIR, SCENES_DIR

    parse = build_parser().parse_args
    args = parse(["house", "eval", "--agent", "dps-max", "--duration-s", "10",
                  "--scene", "house_cubicle_a", "--policy", "house/house_dependent"])
    assert args.scene == SCENES_DIR / "house_cubicle_a.xml"
    assert args.policy == POLICIES_DIR / "house" / "house_dependent.pt"
    assert parse(["house", "eval", "--agent", "coverage", "--duration-s", "10"]).scene == (
        SCENES_DIR / "house_default.xml")
    monkeypatch.chdir(tmp_path)
    (tmp_path / "house_cubicle_a").write_text("<mujoco/>")  # a file of that name, here
    args = parse(["house", "eval", "--agent", "coverage", "--duration-s", "10",
                  "--scene", "house_cubicle_a"])
    assert args.scene == tmp_path.joinpath("house_cubicle_a").relative_to(tmp_path)
