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
                    "--out", str(finished), "--max-steps", "10"])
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
    assert main([*COMPARE, "--instance", "0,3", "--policy", str(tmp_path / "p{instance}.pt")]) == 0
    summary = json.loads(capsys.readouterr().out)
    per_instance = summary["instances"]
    assert [one["instance"] for one in per_instance] == [0, 3]
    for one in per_instance:
        assert len(one["runs"]) == 2
        runs_mean = sum(r["dps_diff_pct"] for r in one["runs"]) / 2
        assert one["mean_dps_diff_pct"] == pytest.approx(runs_mean)
    # Each instance alone gives the same figures as inside the group.
    assert main([*COMPARE, "--instance", "3", "--policy", str(tmp_path / "p3.pt")]) == 0
    alone = json.loads(capsys.readouterr().out)
    assert alone["runs"] == per_instance[1]["runs"]
    overall = (per_instance[0]["mean_dps_diff_pct"] + per_instance[1]["mean_dps_diff_pct"]) / 2
    assert summary["mean_dps_diff_pct"] == pytest.approx(overall)


@pytest.mark.usefixtures("torch_threads_kept")
def test_compare_over_instances_needs_a_policy_pattern(capsys):
    assert main([*COMPARE, "--instance", "0,1", "--policy", str(SHIPPED)]) == 2
    assert "{instance}" in capsys.readouterr().err


@pytest.mark.parametrize(
    "args",
    [
        [*COMPARE[:-1], "--instance", "0", "--policy", "p{x}.pt"],
        ["grid", "train", "--events", "periodic", "--bound", "1", "--instance", "0",
         "--out", "p{x}.pt", "--max-steps", "10"],
    ],
)
def test_an_unknown_placeholder_in_a_policy_path_gives_one_line_and_exit_2(args):
    done = run_cli(args)
    assert done.returncode == 2 and done.stderr.count("\n") == 1
    assert "placeholders" in done.stderr
