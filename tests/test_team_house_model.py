"""A team in the fast model of the house (``csweep_mj.sim.team_house_model``): the team's
contract kinematically, branching, and a team policy trained there and checked under physics."""

import hashlib
import json
import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from csweep_mj.agents.checkpoint import load_policy
from csweep_mj.sim.costmap import CostmapConfig
from csweep_mj.sim.house_env import HouseConfig
from csweep_mj.sim.house_model import CubicleDraws, HouseModelSpec, HouseModelWorld, ModelConfig
from csweep_mj.sim.planner import NoPathError
from csweep_mj.sim.scene import load_scene
from csweep_mj.sim.team_house import TeamError
from csweep_mj.sim.team_house_model import TeamHouseModelWorld

ROOM = Path(__file__).parent / "data" / "tiny_cubicle_room.xml"
COARSE = HouseConfig(costmap=CostmapConfig(resolution_m=0.2), wheel_speed_noise=0.1,
                     stop_midway_prob=0.05)


def team_model(robots=3, team_channel=False, randomize=True):
    return TeamHouseModelWorld(load_scene(ROOM), robots, COARSE, 0,
                               ModelConfig(cubicle=CubicleDraws(randomize=randomize)),
                               team_channel=team_channel)


def random_steps(world, rng, n):
    """(obs, reward, info) of ``n`` goals drawn from each step's action mask."""
    out = []
    info = world.last_info
    for _ in range(n):
        valid = np.flatnonzero(info["action_mask"])
        obs, reward, _, _, info = world.step(int(valid[rng.integers(valid.size)]))
        out.append((obs, reward, info))
    world.last_info = info
    return out


def started(world, seed):
    _, world.last_info = world.reset(seed=seed)
    return world


def test_the_team_model_passes_gymnasiums_checker_with_the_team_channel():
    world = team_model(robots=2, team_channel=True)
    check_env(world, skip_render_check=True)
    obs, info = world.reset(seed=0)
    assert obs.shape[0] == 4 and obs[3].sum() >= 1.0  # the other robot in the team channel
    assert info["robot_cells"].shape == (2,) and world.draws_own_start


def test_every_robot_decides_when_its_drive_ends_and_each_event_counts_once_for_one_robot():
    world = started(team_model(robots=3), seed=1)
    steps = random_steps(world, np.random.default_rng(1), 150)
    deciders = [info["robot"] for _, _, info in steps]
    assert set(deciders) == {0, 1, 2}
    assert deciders != [(k + 1) % 3 for k in range(150)]  # asynchronous: no fixed turn
    shares = world.per_robot()
    assert sum(r["detections"] for r in shares) == world.metrics.n_detected > 0
    assert math.isclose(sum(r["distance_m"] for r in shares), world.distance_m)
    assert sum(r["decisions"] for r in shares) == 150
    assert all(r["collisions"] == 0 for r in shares)
    assert world.robot_contacts == world.yields == world.blocks == 0
    times = [info["time_s"] for _, _, info in steps]
    assert times == sorted(times)  # one clock; a step asked at the same tick gives reward 0
    assert all(r == 0.0 for (_, r, info), t0 in zip(steps[1:], times, strict=False)
               if info["time_s"] == t0)


def test_the_same_seed_gives_the_same_team_model_run_bit_for_bit():
    digests = []
    for _ in range(2):
        world = started(team_model(), seed=4)
        digest = hashlib.sha256()
        for obs, reward, info in random_steps(world, np.random.default_rng(4), 60):
            digest.update(obs.tobytes())
            digest.update(np.float64([reward, info["time_s"], info["robot"]]).tobytes())
        digests.append(digest.hexdigest())
    assert digests[0] == digests[1]


def test_a_team_snapshot_restores_the_run_bit_for_bit():
    world = started(team_model(), seed=2)
    random_steps(world, np.random.default_rng(0), 20)
    state, info = world.snapshot(), world.last_info
    outcomes = []
    for _ in range(2):
        world.last_info = info
        run = random_steps(world, np.random.default_rng(9), 15)
        outcomes.append([(o.tobytes(), r, i["robot"], i["time_s"]) for o, r, i in run]
                        + [world.robot_poses(), world.per_robot()])
        world.restore(state)
    assert outcomes[0] == outcomes[1]


def test_each_plan_keeps_clear_of_the_other_robots_where_they_stand():
    world = started(team_model(robots=3, randomize=False), seed=5)
    rng = np.random.default_rng(5)
    footprint_m = 2 * world.chassis_radius_m + world.avoidance.footprint_margin_m
    res_m = world.costmap.resolution_m
    checked = 0
    for _ in range(40):
        valid = np.flatnonzero(world.last_info["action_mask"])
        goal = int(valid[rng.integers(valid.size)])
        poses = world.robot_poses()
        me = poses[world.robot]
        others = [p for k, p in enumerate(poses) if k != world.robot]
        if all(math.dist(me[:2], p[:2]) > footprint_m + 2 * res_m for p in others):
            try:
                waypoints = world.planned_path(goal)
            except NoPathError:  # a goal behind another robot
                waypoints = None
            if waypoints is not None:
                for x, y in waypoints[1:]:
                    for p in others:
                        assert math.dist((x, y), p[:2]) > footprint_m - 2 * res_m
                checked += 1
        random_steps(world, rng, 1)
    assert checked >= 10


def test_one_robot_in_the_spec_is_the_single_model():
    spec = HouseModelSpec(scene=str(ROOM), house=COARSE)
    assert type(spec.make()) is HouseModelWorld
    team = HouseModelSpec(scene=str(ROOM), house=COARSE, robots=2, team_channel=True)
    world = team.make()
    assert isinstance(world, TeamHouseModelWorld) and world.observation_space.shape[0] == 4
    assert team.details(world)["robots"] == 2 and "robots" not in spec.details(spec.make())
    with pytest.raises(TeamError, match="at least 2 robots"):
        TeamHouseModelWorld(load_scene(ROOM), 1)


def csweep(*args):
    return subprocess.run([sys.executable, "-m", "csweep_mj.cli", *args], capture_output=True,
                          text=True, check=False)


TRAIN = ["house", "train", "--world", "model", "--scene", str(ROOM), "--resolution-m", "0.4",
         "--no-wait", "--branches", "1", "--max-steps", "50", "--eval-interval", "50",
         "--eval-duration-s", "30", "--eval-poses=1,1,0", "--physics-check-s", "30",
         "--threads", "1"]


def test_a_team_trained_in_the_model_is_checked_with_its_team_under_physics(tmp_path):
    alone, out = tmp_path / "alone.pt", tmp_path / "team.pt"
    done = csweep(*TRAIN, "--out", str(alone))
    assert done.returncode == 0, done.stderr
    done = csweep(*TRAIN, "--robots", "2", "--team-channel", "--init-policy", str(alone),
                  "--out", str(out))
    assert done.returncode == 0, done.stderr
    metadata = load_policy(out).metadata
    details = metadata.world_details
    assert details["robots"] == 2 and details["team_channel"] is True
    assert metadata.world.channels == load_policy(alone).metadata.world.channels + 1
    (check,) = details["physics_check"]
    assert check["decisions"] > 0 and check["pose"] == [1.0, 1.0, 0.0]
    run = csweep("house", "eval", "--scene", str(ROOM), "--agent", "dps-max", "--policy",
                 str(out), "--robots", "2", "--team-channel", "--duration-s", "30", "--json")
    assert run.returncode == 0, run.stderr
    assert json.loads(run.stdout)["robots"] == 2
    alone = csweep("house", "eval", "--scene", str(ROOM), "--agent", "dps-max", "--policy",
                   str(out), "--duration-s", "30", "--json")
    assert alone.returncode == 2 and alone.stderr.count("\n") == 1, alone.stderr


@pytest.mark.parametrize("args, fragment", [
    (["--world", "data", "--data", "x.npz", "--robots", "2"], "--robots: for --world model"),
    (["--world", "model", "--scene", str(ROOM), "--team-channel"], "needs a team"),
    (["--world", "model", "--scene", str(ROOM), "--robots", "2", "--team-channel",
      "--init-policy", "house/house_dependent"], "--init-policy: policy does not fit"),
    (["--world", "data", "--data", "x.npz", "--init-policy", "house/house_dependent"],
     "--init-policy: for --world model"),
])
def test_hostile_team_training_flags_give_one_line_and_exit_2(tmp_path, args, fragment):
    done = csweep("house", "train", "--out", str(tmp_path / "p.pt"), *args)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert fragment in done.stderr and not (tmp_path / "p.pt").exists()


@pytest.mark.parametrize("robots", [1, 2])
def test_the_physics_world_of_a_model_spec_has_the_models_drawn_sources(robots):
    """A scene without sources draws them from the spec's event instance in both worlds (the
    physics check runs a policy where its training's sources were)."""
    room = str(Path(__file__).parents[1] / "assets" / "scenes" / "house_cubicle_a.xml")
    house = HouseConfig(costmap=CostmapConfig(resolution_m=0.5))
    pose = (-7.5, 7.5, 0.0)
    spec = HouseModelSpec(scene=room, house=house, eval_poses=(pose,), event_instance=5,
                          robots=robots)
    (model,) = spec.make_eval_worlds()
    physics = spec.physics_world(pose)
    model.reset(seed=0)
    physics.reset(seed=0)
    np.testing.assert_array_equal(physics.source_positions_m, model.source_positions_m)
    assert getattr(physics, "n_robots", 1) == robots
    other = HouseModelSpec(scene=room, house=house, eval_poses=(pose,), robots=robots)
    elsewhere = other.physics_world(pose)
    elsewhere.reset(seed=0)
    assert not np.array_equal(elsewhere.source_positions_m, physics.source_positions_m)
