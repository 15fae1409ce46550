"""The furniture experiment: per-source counts, goals near the cubicle, the pose grid's outputs."""

import json
import math
from pathlib import Path

import numpy as np
import pytest

from csweep_mj.experiments.furniture import (
    FurnitureError,
    FurnitureGrid,
    HouseRun,
    is_trained_pose,
    run_grid,
    run_house,
    write_outputs,
)
from csweep_mj.record.reader import read_recording
from csweep_mj.sim.costmap import CostmapConfig
from csweep_mj.sim.house_env import HouseConfig
from csweep_mj.sim.house_measures import NEAR_CUBICLE_M

SCENE = str(Path(__file__).parents[1] / "assets" / "scenes" / "empty_room_cubicle.xml")
COARSE = HouseConfig(costmap=CostmapConfig(resolution_m=0.5))
"""0.5 m cells: the empty room's grid is 31 x 31, so runs are quick."""
POSES = ((-3.0, 3.0, 0.0), (3.0, 3.0, math.pi / 2))


@pytest.fixture(scope="module")
def recorded_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[dict, Path]:
    path = tmp_path_factory.mktemp("run") / "run.mcap"
    run = HouseRun(SCENE, POSES[1], "coverage", seed=1, duration_s=240, warmup_s=30,
                   house=COARSE, record=str(path))
    return run_house(run), path


def test_per_source_counts_add_up_to_the_run_totals(recorded_run: tuple[dict, Path]) -> None:
    row, _ = recorded_run
    sources = row["sources"]
    assert [s["name"] for s in sources] == ["event_source_fixed", "event_source_desk"]
    assert [s["on_cubicle"] for s in sources] == [False, True]
    assert [s["period_s"] for s in sources] == [25.0, 10.0]
    assert sum(s["detections"] for s in sources) == row["detections"]
    assert sum(s["events"] for s in sources) == row["events_total"]
    assert row["detections"] > 0
    # the desk source moved with the cubicle: 0.85 m along the cubicle's local +y, turned 90 deg
    desk = sources[1]
    assert (desk["x_m"], desk["y_m"]) == pytest.approx((3.0 - 0.85, 3.0), abs=1e-6)


def test_goals_near_cubicle_is_the_share_of_recorded_goals_within_3_m(
    recorded_run: tuple[dict, Path],
) -> None:
    row, path = recorded_run
    recording = read_recording(path)
    start_s = 30.0
    goals = recording.goal_xy_m[recording.goal_t_s >= start_s - 1e-9]
    distance_m = np.hypot(goals[:, 0] - 3.0, goals[:, 1] - 3.0)
    # the recorded goal is the goal cell's centre, where the tally measures from too
    assert row["goals_near_cubicle"] == pytest.approx(np.mean(distance_m <= NEAR_CUBICLE_M))
    assert 0 < row["goals_near_cubicle"] < 1
    assert len(goals) == row["decisions"]


def test_a_pose_seen_in_training_is_recognised_within_5_cm_and_1_degree() -> None:
    trained = [(-3.0, 3.0, 0.0), (3.0, 3.0, math.pi / 2)]
    assert is_trained_pose((-3.02, 3.0, math.radians(0.5)), trained)
    assert is_trained_pose((3.0, 3.0, math.pi / 2 + 2 * math.pi), trained)
    assert not is_trained_pose((-3.0, 3.2, 0.0), trained)
    assert not is_trained_pose((3.0, 3.0, 0.0), trained)


def test_a_grid_without_what_it_needs_is_refused() -> None:
    with pytest.raises(FurnitureError, match="needs --policy"):
        FurnitureGrid(SCENE, POSES, ("dps-max",), (0,), 60, "out")
    with pytest.raises(FurnitureError, match="poses"):
        FurnitureGrid(SCENE, (), ("coverage",), (0,), 60, "out")
    with pytest.raises(FurnitureError, match="which --agents does not name"):
        FurnitureGrid(SCENE, POSES, ("adt-greedy",), (0,), 60, "out", policy="p.pt")
    with pytest.raises(FurnitureError, match="seeds repeat"):
        FurnitureGrid(SCENE, POSES, ("coverage",), (0, 0), 60, "out")
    with pytest.raises(FurnitureError, match="agents repeat"):
        FurnitureGrid(SCENE, POSES, ("coverage", "coverage"), (0,), 60, "out")


def test_workers_give_the_rows_one_process_gives_in_the_grid_order(tmp_path: Path) -> None:
    def grid(out: Path) -> FurnitureGrid:
        return FurnitureGrid(SCENE, POSES, ("adt-greedy", "coverage"), (0, 1), 90, str(out),
                             house=COARSE)

    serial = run_grid(grid(tmp_path / "a"), workers=1)
    parallel = run_grid(grid(tmp_path / "b"), workers=2)
    strip = [{k: v for k, v in r.items() if k != "recording"} for r in serial]
    assert strip == [{k: v for k, v in r.items() if k != "recording"} for r in parallel]
    assert [(r["pose"], r["agent"], r["seed"]) for r in serial] == [
        (list(p), a, s) for p in POSES for a in ("adt-greedy", "coverage") for s in (0, 1)
    ]
    # only the figure's runs (first agent, first seed, each pose) are recorded
    assert sorted(p.name for p in (tmp_path / "a" / "runs").iterdir()) == [
        "pose0_adt-greedy_seed0.mcap", "pose1_adt-greedy_seed0.mcap"
    ]

    earlier = tmp_path / "a" / "runs" / "pose7_random_seed3.mcap"  # an earlier grid's run
    earlier.write_bytes(b"an earlier grid's recording")
    paths = write_outputs(grid(tmp_path / "a"), serial)
    assert sorted(p.name for p in (tmp_path / "a" / "runs").iterdir()) == [
        "pose0_adt-greedy_seed0.mcap", "pose1_adt-greedy_seed0.mcap"
    ]
    document = json.loads(paths["results.json"].read_text())
    assert len(document["runs"]) == 8 and len(document["summary"]) == 4
    first = document["summary"][0]
    assert first["dps"] == pytest.approx(np.median([r["dps"] for r in serial[:2]]))
    table = paths["results.md"].read_text()
    assert table.count("\n| (") == 4 and "det. event_source_desk" in table
    import cv2

    image = cv2.imread(str(paths["figure4.png"]))
    assert image.shape == (640, 2 * 640, 3)
