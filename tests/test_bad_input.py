"""Bad input to every command: one line on stderr, exit 2, no traceback, no file changed.

Each case runs in a folder that already holds one output of every kind a command writes
(a trace, a table, a recording, a costmap, a policy, a furniture folder) and the damaged inputs
the cases name; after the command the folder must be exactly as it was.
"""

import json
from pathlib import Path

import pytest
import torch

from csweep_mj.agents.resume import RESUME_FORMAT, RESUME_FORMAT_VERSION
from csweep_mj.cli import main
from csweep_mj.paths import POLICIES_DIR, SCENES_DIR

SHIPPED = POLICIES_DIR / "grid" / "periodic_b1_i0.pt"
HOUSE = str(SCENES_DIR / "house_default.xml")
TINY_ROOM = Path(__file__).parent / "data" / "tiny_room.xml"
GRID = ["--events", "periodic", "--bound", "1", "--instance", "0"]
EVAL = ["grid", "eval", "--agent", "adt-greedy", *GRID, "--steps", "100"]
DPS_MAX = ["grid", "eval", "--agent", "dps-max", *GRID, "--steps", "100", "--policy"]
HOUSE_EVAL = ["house", "eval", "--agent", "random", "--scene", HOUSE, "--duration-s", "5"]
TRAIN = ["grid", "train", *GRID, "--max-steps", "50", "--out"]


def _policy_record(path: Path) -> dict:
    return torch.load(path, map_location="cpu", weights_only=True)


@pytest.fixture
def folder(tmp_path, monkeypatch):
    """A folder with every kind of output already there, and the damaged inputs."""
    monkeypatch.chdir(tmp_path)
    Path("old.jsonl").write_text("{}\n")
    Path("old.md").write_text("a table\n")
    Path("old.mcap").write_bytes(b"an earlier recording")
    Path("old.npy").write_bytes(b"an earlier costmap")
    Path("old.png").write_bytes(b"an earlier picture")
    Path("old.npz").write_bytes(b"earlier data")
    Path("finished.pt").write_bytes(SHIPPED.read_bytes())
    Path("results").mkdir()
    Path("results", "results.md").write_text("earlier results\n")
    record = _policy_record(SHIPPED)
    torch.save({**record, "params": torch.full_like(record["params"], float("nan"))}, "nan.pt")
    torch.save({**record, "params": torch.full_like(record["params"], 1e38)}, "huge.pt")
    banana = {**json.loads(record["metadata"]), "reward_mode": "banana"}
    torch.save({**record, "metadata": json.dumps(banana)}, "banana.pt")
    wide = json.loads(record["metadata"])
    wide["network"]["fc_units"] = 1_000_000_000
    torch.save({**record, "metadata": json.dumps(wide)}, "wide.pt")
    meta = json.loads(record["metadata"])
    meta["network"]["fc_units"] = -5
    torch.save({**record, "metadata": json.dumps(meta)}, "fc.pt")
    torch.save({"format": RESUME_FORMAT, "format_version": RESUME_FORMAT_VERSION}, "p.pt.resume")
    rows = ["#" * 500] + ["#" + "." * 498 + "#"] * 498 + ["#" * 500]
    Path("big.txt").write_text("\n".join(rows) + "\n")
    text = TINY_ROOM.read_text()
    Path("huge.xml").write_text(text.replace('size="3 3 0.05"', 'size="150 150 0.05"'))
    Path("in_wall.xml").write_text(text.replace('pos="2.2 2.2 0.05"', 'pos="2.9 0 0.05"'))
    Path("free_body.xml").write_text(text.replace(
        "</worldbody>",
        '<body name="ball" pos="1 1 0.5"><freejoint/><geom type="sphere" size="0.1"/></body>'
        "</worldbody>",
    ))
    Path("nan_geom.xml").write_text(
        '<mujoco><worldbody><geom type="box" size="nan 1 1"/></worldbody></mujoco>'
    )
    Path("no_image.yaml").write_text("image: missing.pgm\nresolution: 0.1\norigin: [0, 0, 0]\n")
    Path("rotated.yaml").write_text("image: missing.pgm\nresolution: 0.1\norigin: [0, 0, 0.5]\n")
    return tmp_path


def _snapshot(root: Path) -> dict[str, bytes]:
    files = sorted(p for p in root.rglob("*") if p.is_file())
    return {str(p.relative_to(root)): p.read_bytes() for p in files}


CASES = {
    # the gridworld
    "negative seed": ([*EVAL, "--seed", "-1"], "non-negative"),
    "nan alpha": ([*EVAL, "--alpha", "nan"], "finite"),
    "infinite alpha": ([*EVAL, "--alpha", "inf"], "finite"),
    "zero alpha": ([*EVAL, "--alpha", "0"], "positive"),
    "negative alpha": ([*EVAL, "--alpha", "-0.1"], "finite number >= 0"),
    "nan lifetime": ([*EVAL, "--lifetime-s", "nan"], "finite"),
    "a map too large": ([*EVAL, "--map", "big.txt"], "free cells are supported"),
    "a policy with NaN weights": ([*DPS_MAX, "nan.pt"], "NaN or infinite"),
    "a policy with weights of 1e38": ([*DPS_MAX, "huge.pt"], "beyond +-10000 (largest 1e+38)"),
    "a policy of an unknown reward mode": ([*DPS_MAX, "banana.pt"],
                                           "unknown reward mode 'banana'"),
    "impossible layers": ([*DPS_MAX, "fc.pt"], "fc_units=-5"),
    "trace not jsonl": ([*EVAL, "--trace", "t.txt"], "must end in .jsonl"),
    "smdp-rate with the td-error rho rule": (
        [*TRAIN, "p.pt", "--reward", "smdp-rate", "--rho-rule", "td-error"],
        "follows the observed rate",
    ),
    "trace exists": ([*EVAL, "--trace", "old.jsonl"], "exists: pass --force"),
    "compare table exists": (
        ["grid", "compare", "--agent", "coverage", *GRID, "--markdown", "old.md"],
        "exists: pass --force",
    ),
    "negative compare seed": (["grid", "compare", "--agent", "coverage", *GRID, "--seeds", "0,-2"],
                              "non-negative"),
    "resume file missing keys": ([*TRAIN, "p.pt"], "incomplete"),
    "train over a finished policy": ([*TRAIN, "finished.pt"], "finished policy"),
    "negative training seed": ([*TRAIN, "new.pt", "--seed", "-3"], "non-negative"),
    # the house
    "nan start": ([*HOUSE_EVAL, "--start=nan,nan"], "finite"),
    "camera too large": ([*HOUSE_EVAL, "--record", "r.mcap", "--camera-px", "100000"],
                         "at most 4096"),
    "camera without a recording": ([*HOUSE_EVAL, "--camera-hz", "1"], "add --record"),
    "pose rate without a recording": ([*HOUSE_EVAL, "--pose-rate-hz", "10"], "add --record"),
    "image named .mcap": ([*HOUSE_EVAL, "--image", "old.mcap", "--force"], "must end in .png"),
    "recording exists": ([*HOUSE_EVAL, "--record", "old.mcap"], "exists: pass --force"),
    "image exists": ([*HOUSE_EVAL, "--image", "old.png"], "exists: pass --force"),
    "a house too large": (["house", "eval", "--agent", "random", "--scene", "huge.xml",
                           "--duration-s", "5"], "3,000 x 3,000 cells"),
    "a house too large for the decision grid": (
        ["house", "eval", "--agent", "random", "--scene", "huge.xml", "--duration-s", "5",
         "--resolution-m", "0.2"], "free cells are supported"),
    "a source inside a wall": (["house", "eval", "--agent", "random", "--scene", "in_wall.xml",
                                "--duration-s", "5"], "inside geom wall_e"),
    "costmap png named .jpg": (["costmap", "--scene", HOUSE, "--out", "c.npy", "--png", "c.jpg"],
                               "must end in .png"),
    "costmap exists": (["costmap", "--scene", HOUSE, "--out", "old.npy"], "exists: pass --force"),
    "collect data exists": (["house", "collect", "--scene", HOUSE, "--route",
                             str(TINY_ROOM.parent / "tiny_room_route.json"), "--duration-s", "5",
                             "--out", "old.npz"], "exists: pass --force"),
    "house train over a finished policy": (["house", "train", "--data", "old.npz", "--out",
                                            "finished.pt"], "finished policy"),
    "house train with a zero rho step": (["house", "train", "--data", "old.npz", "--out",
                                          "new.pt", "--rho-step", "0"], "must be positive"),
    "house train with an epsilon above 1": (["house", "train", "--data", "old.npz", "--out",
                                             "new.pt", "--online-epsilon", "2"], "in [0, 1]"),
    "furniture folder holds results": (["house", "furniture", "--scene", HOUSE, "--poses",
                                        "0,0,0", "--duration-s", "5", "--out-dir", "results"],
                                       "holds earlier results"),
    "house eval at cells too coarse for any free one": (
        ["house", "eval", "--scene", HOUSE, "--agent", "adt-greedy", "--duration-s", "5",
         "--resolution-m", "20"], "no free cell once its obstacles are inflated"),
    "grid train into a text file": ([*TRAIN, "a.txt"], "must be a .pt file in an existing"),
    "grid train into a missing folder": ([*TRAIN, "missing/p.pt"], "in an existing folder"),
    "a sweep into an empty path": (["sweep", "--dir", "", "--instances", "0"], "an empty path"),
    "a sweep report into an empty path": (["sweep", "report", "results", "--out", ""],
                                          "an empty path"),
    "a scene with a NaN size (no MuJoCo log left behind)": (
        ["house", "eval", "--scene", "nan_geom.xml", "--agent", "adt-greedy", "--duration-s",
         "5"], "nan_geom.xml: has no floor"),
    "a run of 1e17 simulated seconds": (
        ["grid", "eval", "--agent", "coverage", "--events", "periodic", "--bound", "1",
         "--instance", "0", "--steps", "100000000000000000"], "at most 10,000,000 simulated"),
    "a house collection of 1e17 s": (
        ["house", "collect", "--scene", HOUSE, "--route", "r.json", "--duration-s", "1e17",
         "--out", "d.npz"], "at most 10,000,000 simulated seconds, got '1e17'"),
    "a training of a billion steps": ([*TRAIN[:-3], "--max-steps", "1000000000", "--out",
                                       "p.pt"], "at most 100,000,000 training steps"),
    "a scene with a free-jointed body": (
        ["house", "eval", "--scene", "free_body.xml", "--agent", "adt-greedy", "--duration-s",
         "5"], "lets body 'ball' move; a scene is static"),
    "a policy of a billion-unit layer": ([*DPS_MAX, "wide.pt"], "over the budget of 50,000,000"),
    "house eval at 1 mm cells": (
        ["house", "eval", "--scene", HOUSE, "--agent", "adt-greedy", "--duration-s", "5",
         "--resolution-m", "0.001"], "30,000 x 30,000 cells"),
    "a costmap at 1e-9 m cells": (["costmap", "--scene", HOUSE, "--out", "c.npy",
                                   "--resolution-m", "1e-9"], "over the budget of 4,000,000"),
    "a scene name that is not UTF-8": (
        ["house", "eval", "--scene", "h\udcff.xml", "--agent", "adt-greedy", "--duration-s", "5"],
        "h\\udcff.xml is not a UTF-8 name"),
    "a recording name that is not UTF-8": ([*HOUSE_EVAL, "--record", "r\udcfe.mcap"],
                                           "is not a UTF-8 name"),
    "a Ray address where nothing listens": (
        ["sweep", "--executor", "ray", "--ray-address", "127.0.0.1:1", "--dir", "s"],
        "no Ray cluster answers at 127.0.0.1:1"),
    "a flag given twice": (["grid", "eval", "--agent", "coverage", "--events", "periodic",
                            "--events", "binomial", "--bound", "1", "--instance", "0",
                            "--steps", "10"], "argument --events: given twice"),
    "a flag given twice in a group": (["house", "train", "--world", "model", "--scene", HOUSE,
                                       "--no-wait", "--no-wait", "--out", "p.pt"],
                                      "argument --no-wait: given twice"),
    "repeated run seeds": (["grid", "compare", "--events", "periodic", "--bound", "1",
                            "--instance", "0", "--seeds", "0,0"], "values repeat: '0,0'"),
    "repeated event kinds in a sweep": (["sweep", "--events", "binomial,binomial", "--dir", "s"],
                                        "values repeat: 'binomial,binomial'"),
    "sweep of a negative instance": (["sweep", "--instances", "-1", "--dir", "s"],
                                     "must be non-negative integers, got '-1'"),
    "house eval with the person follower": (
        ["house", "eval", "--scene", HOUSE, "--agent", "person-follower", "--duration-s", "5"],
        "only the gridworld has"),
    "furniture with a second pose that does not fit": (
        ["house", "furniture", "--scene", HOUSE, "--poses=-7.5,7.5,0;0,7.5,0", "--agents",
         "adt-greedy", "--seeds", "0", "--duration-s", "5", "--out-dir", "new_results"],
        "overlaps the static geom"),
    "a map without its image": (["import-map", "no_image.yaml", "--out", "s.xml"],
                                "cannot read its image"),
    "a rotated map": (["import-map", "rotated.yaml", "--out", "s.xml"], "rotated origin"),
    "a scene over an earlier one": (["import-map", "no_image.yaml", "--out", "in_wall.xml"],
                                    "exists: pass --force"),
    # recordings and the rest
    "render png exists": (["render", "old.mcap", "--out", "old.png"], "exists: pass --force"),
    "render size too large": (["render", "old.mcap", "--out", "r.png", "--size", "99999"],
                              "at most 4096"),
    "recover output exists": (["recover", "old.mcap", "old.npy"], "must end in .mcap"),
    "recover over an earlier output": (["recover", "x.mcap", "old.mcap"], "exists: pass --force"),
    "bench of an unknown row": (["bench", "--only", "nonsense"], "no benchmark rows"),
}


@pytest.mark.parametrize(("args", "fragment"), CASES.values(), ids=CASES.keys())
def test_bad_input_is_one_line_exit_2_and_changes_no_file(folder, capsys, args, fragment):
    before = _snapshot(folder)
    try:
        code = main(args)
    except SystemExit as exit_:  # argparse's refusals
        code = exit_.code
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert fragment in err, err
    assert _snapshot(folder) == before


def test_a_policy_trained_on_other_events_runs_with_a_warning(capsys):
    code = main(["grid", "eval", "--agent", "dps-max", "--events", "binomial", "--bound", "1",
                 "--instance", "3", "--steps", "100", "--policy", str(SHIPPED), "--json"])
    err = capsys.readouterr().err
    assert code == 0
    assert err.count("\n") == 1 and "warning" in err
    assert "events binomial (trained: periodic)" in err and "instance 3 (trained: 0)" in err
