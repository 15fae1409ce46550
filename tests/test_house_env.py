"""The MuJoCo house world: driving, detection, cubicle moves, the CLI, bad input."""

import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.world import UNCERTAINTY_CHANNEL
from csweep_mj.sim.house_agents import make_house_agent
from csweep_mj.sim.house_env import HouseError, HouseWorld
from csweep_mj.sim.scene import SCENES_DIR, load_scene

OTHER_HOUSE = Path(__file__).parent / "data" / "other_house.xml"


def house(path=SCENES_DIR / "house_default.xml", **kwargs):
    return HouseWorld(load_scene(path, **kwargs))


def test_coverage_drives_through_the_doorways_of_a_house_it_never_saw():
    world = house(OTHER_HOUSE)
    agent = make_house_agent("coverage", world, seed=0)
    obs, info = world.reset(seed=0, options={"start_xy_m": (35.0, -8.0)})
    agent.reset(obs, info)
    rooms = {"west": (35.0, -8.0), "north-east": (42.0, -7.5), "south-east": (41.0, -13.0)}
    while world.time_s < 900:
        action = agent.act(obs, info)
        obs, reward, _, _, info = world.step(action)
        agent.observe(action, reward, obs, info)
        if all(obs[UNCERTAINTY_CHANNEL].flat[world.cell_of(*xy)] > 0 for xy in rooms.values()):
            break
    seen = obs[UNCERTAINTY_CHANNEL].ravel() > 0
    unseen = [name for name, xy in rooms.items() if not seen[world.cell_of(*xy)]]
    assert not unseen, f"rooms never reached: {unseen}"
    assert world.failures == 0 and world.scene.robot.is_upright(world.scene.data)


def test_robot_arrives_at_a_goal_and_the_step_takes_simulated_time():
    world = house()
    obs, info = world.reset(seed=0, options={"start_xy_m": (-7.5, 2.0)})
    goal = world.cell_of(-3.0, 2.0)
    obs, _, _, _, info = world.step(goal)
    x_m, y_m, _ = world.robot_xy_yaw()
    assert info["status"] == "arrived" and math.hypot(x_m + 3.0, y_m - 2.0) < 0.3
    assert 4.5 / 0.6 < info["duration_s"] < 30 and info["time_s"] == info["duration_s"]
    assert 4.0 < info["distance_m"] < 6.0 and info["collisions"] == 0
    assert obs[1].flat[info["robot_cell"]] == 1.0


def test_events_near_the_robot_are_detected_within_the_radius():
    world = house(SCENES_DIR / "empty_room_cubicle.xml")
    world.reset(seed=0)
    source_xy = world.source_positions_m[0]
    start = (source_xy[0] + 1.2, source_xy[1] - 1.0)  # within 2 m of the desk source
    _, info = world.reset(seed=0, options={"start_xy_m": start})
    total = 0
    for _ in range(60):
        _, _, _, _, info = world.step(info["robot_cell"])  # wait where it is
        total += info["detections"]
    period = world.locations[0].period_s
    assert 60 // period - 1 <= total <= 60 // period + 1  # every desk event, seen at once


def test_unreachable_or_blocked_goal_waits_one_second():
    world = house()
    _, info = world.reset(seed=0)
    blocked = int(np.flatnonzero(~info["action_mask"])[0])
    _, _, _, _, info2 = world.step(blocked)
    assert info2["invalid_action"] and info2["duration_s"] == pytest.approx(1.0)


def test_moving_the_cubicle_changes_the_costmap_only_where_it_was_and_is():
    world = house(SCENES_DIR / "empty_room_cubicle.xml")
    before = world.costmap.grid.copy()
    world.move_cubicle((3.0, 3.0, 0.0))
    after = world.costmap.grid
    changed = np.argwhere(before != after)
    assert changed.size
    xy = np.array([world.costmap.cell_to_world(r, c) for r, c in changed])
    # Every changed cell lies within the cubicle's footprint radius of its old or new place.
    new_xy = np.array([3.0, 3.0])
    old_mask = before != 0
    assert (np.linalg.norm(xy - new_xy, axis=1) < 2.5).sum() > 0
    far_from_new = xy[np.linalg.norm(xy - new_xy, axis=1) >= 2.5]
    assert all(old_mask[world.costmap.world_to_cell(*p)] for p in far_from_new)


def test_same_seed_gives_the_same_house_run():
    def run():
        world = house()
        agent = make_house_agent("random", world, seed=3)
        m = evaluate(world, agent, seed=3, steps_s=60)
        return m, world.robot_xy_yaw()

    assert run() == run()


def test_start_on_an_obstacle_is_refused():
    world = house()
    with pytest.raises(HouseError, match="not on free space"):
        world.reset(seed=0, options={"start_xy_m": (-15.0, 0.0)})


def run_cli(args):
    return subprocess.run([sys.executable, "-m", "csweep_mj.cli", *args],
                          capture_output=True, text=True, check=False)


def test_house_eval_json_has_the_grid_keys_and_the_house_keys():
    done = run_cli(["house", "eval", "--agent", "coverage", "--scene",
                    str(SCENES_DIR / "house_default.xml"), "--duration-s", "60", "--json"])
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert {"dps", "adt", "dps_upper_bound", "events_total", "detections", "sim_time_s",
            "decisions", "distance_m", "failures", "collisions"} <= result.keys()
    assert result["sim_time_s"] == 60


@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["--scene", "{tmp}/broken.xml"], "does not parse"),
        (["--scene", "{tmp}/missing.xml"], "not found"),
        (["--cubicle", "-15,0,0"], "cubicle at (-15, 0"),
        (["--cubicle", "1,2"], "X,Y,YAW"),
        (["--start", "-15,0"], "not on free space"),
        (["--agent", "oracle"], "unknown agent"),
    ],
)
def test_bad_house_input_gives_one_line_and_exit_2(tmp_path, args, fragment):
    (tmp_path / "broken.xml").write_text("<mujoco><worldbody><geom type=</mujoco>")
    base = {"--agent": "random", "--scene": str(SCENES_DIR / "house_default.xml"),
            "--duration-s": "10"}
    extra = []
    for flag, value in zip(args[::2], args[1::2], strict=True):
        value = value.format(tmp=tmp_path)
        if flag in base:
            base[flag] = value
        else:
            extra.append(f"{flag}={value}")  # "=" lets a value start with "-"
    cli = ["house", "eval", *(x for kv in base.items() for x in kv), *extra]
    done = run_cli(cli)
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.count("\n") == 1 and fragment in done.stderr, done.stderr


def test_coarse_grid_paths_are_collision_free_and_timed_at_cruise_speed():
    from csweep_mj.sim.decision_grid import CoarseWorld
    from csweep_mj.sim.planner import line_of_sight

    world = house()
    world.reset(seed=0)
    coarse = CoarseWorld(world, stride_m=1.0)
    assert coarse.grid_shape == (30, 30) and 400 < coarse.free_cells.size < 900
    inflated = world.inflated_costmap()
    width = world.grid_shape[1]
    src = int(coarse.free_cells[0])
    table = coarse.path_table(src)
    for j in range(0, coarse.free_cells.size, 37):
        cells = table.cells[j, : table.lengths[j]]
        fine = [divmod(coarse.fine_cell(int(b)), width) for b in [src, *cells.tolist()]]
        hops = list(itertools.pairwise(fine))
        assert all(line_of_sight(inflated, a, b) for a, b in hops)
        metres = sum(0.1 * np.hypot(a[0] - b[0], a[1] - b[1]) for a, b in hops)
        if cells.size and cells[-1] != src:
            assert table.duration_s[j] == pytest.approx(metres / world.cruise_speed_mps)


def test_adt_greedy_detects_more_than_random_in_the_house():
    def dps(name):
        world = house()
        agent = make_house_agent(name, world, seed=0)
        return evaluate(world, agent, seed=0, steps_s=900).dps

    assert dps("adt-greedy") > dps("random")


def test_a_fallen_robot_stops_the_run_with_a_clear_error():
    from csweep_mj.sim.robot import RobotError

    world = house()
    world.reset(seed=0, options={"start_xy_m": (-7.5, 2.0)})
    data = world.scene.data
    joint = world.scene.model.body_jntadr[world.scene.robot.body_id]
    adr = world.scene.model.jnt_qposadr[joint]
    data.qpos[adr + 2] += 0.3  # lift it and lay it on its side: it lands fallen over
    data.qpos[adr + 3 : adr + 7] = (np.cos(np.pi / 4), np.sin(np.pi / 4), 0.0, 0.0)
    with pytest.raises(RobotError, match=r"fell over|left the floor"):
        world.step(world.cell_of(-3.0, 2.0))


def test_dps_max_acts_in_the_house_with_the_papers_300_by_300_network(tmp_path):
    from csweep_mj.agents.checkpoint import (
        PolicyMetadata,
        network_to_dict,
        save_policy,
        world_identity,
    )
    from csweep_mj.agents.qnet import PAPER_CONFIG, QNet

    world = house()
    world.reset(seed=0)
    net = QNet(world.grid_shape, 3, PAPER_CONFIG, seeds=(0,))
    metadata = PolicyMetadata(
        world=world_identity(world), network=network_to_dict(PAPER_CONFIG),
        reward_mode="telescoping", training_steps=0, eval_dps=0.0, rho=0.0,
        package_version="test", command="an untrained network, for the interface",
    )
    path = tmp_path / "house.pt"
    save_policy(path, net.params.detach()[0], metadata)
    agent = make_house_agent("dps-max", world, seed=0, policy=path)
    m = evaluate(world, agent, seed=0, steps_s=30)
    assert m.sim_time_s == 30 and m.decisions >= 1
    moved = house(SCENES_DIR / "house_cubicle_b.xml")  # the same house, the cubicle elsewhere
    make_house_agent("dps-max", moved, seed=0, policy=path)  # fits: the cubicle may move


class _PlanLog:
    """Keeps the plans a house run hands its observer."""

    def __init__(self):
        self.plans = []

    def on_reset(self, world):
        pass

    def on_tick(self, t_s, pose):
        pass

    def on_decision(self, t_s, goal_cell, goal_xy_m, plan_xy_m):
        self.plans.append(plan_xy_m)

    def on_detection(self, t_s, source, occurred_s):
        pass

    def on_step(self, world, info):
        pass


def test_a_robot_in_the_inflated_margin_first_drives_to_the_nearest_free_cell():
    import mujoco

    from csweep_mj.sim.scene import set_cubicle_pose

    scene = load_scene(SCENES_DIR / "empty_room_cubicle.xml")
    set_cubicle_pose(scene, (3.0, -0.5, -90.0))
    world = HouseWorld(scene)
    grid, inflated = world.costmap.grid.astype(bool), world.inflated_costmap()
    res = world.costmap.resolution_m
    obstacle_rows, obstacle_cols = np.nonzero(grid)
    margin = np.argwhere(inflated & ~grid)
    # Margin cells whose centre a resting robot (radius 0.25 m) can stand on: its centre is more
    # than 0.26 m from every obstacle cell's square.
    gap_rows = np.maximum(np.abs(margin[:, :1] - obstacle_rows) - 0.5, 0)
    gap_cols = np.maximum(np.abs(margin[:, 1:] - obstacle_cols) - 0.5, 0)
    standable = margin[np.hypot(gap_rows, gap_cols).min(axis=1) * res > 0.26]
    assert len(standable) > 10
    goal = world.cell_of(-5.0, -5.0)
    for row, col in standable[:: len(standable) // 6][:6]:
        log = _PlanLog()
        world.observer = log
        world.reset(seed=0, options={"start_xy_m": (-5.0, 5.0)})
        x_m, y_m = world.costmap.cell_to_world(int(row), int(col))
        world.scene.robot.place(world.scene.data, x_m, y_m, 0.0)
        mujoco.mj_forward(world.scene.model, world.scene.data)
        start = world._planning_cell()
        *_, info = world.step(goal)
        plan = log.plans[-1]
        assert tuple(plan[0]) == pytest.approx((x_m, y_m), abs=1e-3)
        assert tuple(plan[1]) == world.costmap.cell_to_world(*divmod(start, world.grid_shape[1]))
        assert info["status"] == "arrived" and info["collisions"] == 0, (row, col, info["status"])
