"""Robot teams in the MuJoCo house: every robot a body under physics, checked on every tick."""

import hashlib
import itertools
import json
import math
import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest
from gymnasium.utils.env_checker import check_env

from csweep_mj.record.reader import read_recording
from csweep_mj.record.render import TEAM_RGB, RenderConfig, write_video
from csweep_mj.sim.house_agents import make_house_agent
from csweep_mj.sim.house_env import HouseWorld
from csweep_mj.sim.scene import SCENES_DIR, load_scene
from csweep_mj.sim.team_house import TeamError, TeamHouseWorld

ROOM = SCENES_DIR / "empty_room_fixed_sources.xml"


class CheckedTeamHouse(TeamHouseWorld):
    """A team house that checks after every control tick, from MuJoCo's own contacts and the
    robots' poses, that no two robots interpenetrate and no two chassis overlap."""

    ticks_checked = 0
    closest_m = math.inf

    def _count_contacts(self):
        super()._count_contacts()
        data = self.scene.data
        owner = {g: k for k, r in enumerate(self.scene.robots) for g in r.geom_ids.tolist()}
        for i in range(data.ncon):
            g1, g2 = data.contact.geom[i]
            a, b = owner.get(int(g1)), owner.get(int(g2))
            if a is not None and b is not None and a != b:
                assert data.contact.dist[i] >= -data.contact.includemargin[i], (
                    f"robots {a} and {b} interpenetrate at {self.time_s} s"
                )
        poses = [r.pose(data) for r in self.scene.robots]
        for (xa, ya, _), (xb, yb, _) in itertools.combinations(poses, 2):
            apart_m = math.hypot(xa - xb, ya - yb)
            assert apart_m >= 2 * self.chassis_radius_m, f"chassis overlap at {self.time_s} s"
            self.closest_m = min(self.closest_m, apart_m)
        self.ticks_checked += 1


def team_run(agent_name, robots, duration_s, seed=1, world_class=CheckedTeamHouse):
    world = world_class(load_scene(ROOM, robots=robots), robots)
    agent = make_house_agent(agent_name, world, seed=seed)
    obs, info = world.reset(seed=seed)
    agent.reset(obs, info)
    digest = hashlib.sha256()
    while world.time_s < duration_s:
        action = agent.act(obs, info)
        obs, reward, _, _, info = world.step(action)
        agent.observe(action, reward, obs, info)
        digest.update(np.float64([reward, info["time_s"], info["robot"]]).tobytes())
    for robot in world.scene.robots:
        digest.update(np.float64(robot.pose(world.scene.data)).tobytes())
    return world, digest.hexdigest()


@pytest.mark.parametrize("agent, they_meet", [("adt-greedy", True), ("coverage", False)])
def test_robots_never_touch_and_each_event_counts_once_for_one_robot(agent, they_meet):
    world, _ = team_run(agent, robots=4, duration_s=300)
    assert world.ticks_checked >= 2900
    # ADT-greedy's robots meet (the avoidance rule is tried); coverage keeps to its parts
    assert (world.closest_m < world.avoidance.hold_distance_m) is they_meet
    assert world.robot_contacts == 0 and world.deepest_robot_contact_m == 0.0
    shares = world.per_robot()
    assert sum(r["detections"] for r in shares) == world.metrics.n_detected > 0
    assert math.isclose(sum(r["distance_m"] for r in shares), world.distance_m)
    assert all(r["decisions"] > 0 for r in shares)


def test_a_team_run_is_the_same_for_the_same_seed():
    first, again, other = (team_run("adt-greedy", 2, 90, seed=s)[1] for s in (3, 3, 4))
    assert first == again != other


def test_robots_that_meet_head_on_pass_the_lower_index_first():
    world = CheckedTeamHouse(load_scene(ROOM, robots=2), 2)
    width = world.grid_shape[1]
    goals = [world.cell_of(4.0, 0.0), world.cell_of(-4.0, 0.0)]  # each to behind the other
    _, info = world.reset(seed=0, options={"start_cells": [world.cell_of(x_m, 0.0)
                                                            for x_m in (-2.0, 2.0)]})
    statuses = []
    for _ in range(60):
        robot = info["robot"]
        if robot > 0:
            statuses.append(info["status"])
        _, _, _, _, info = world.step(goals[robot])
        x_m = [world.costmap.cell_to_world(*divmod(int(c), width))[0]
               for c in info["robot_cells"]]
        if x_m[0] > 3.0 and x_m[1] < -3.0:
            break
    assert x_m[0] > 3.0 and x_m[1] < -3.0, statuses  # both got past the other
    assert "yielded" in statuses  # robot 1 gave way
    assert world.robot_contacts == 0 and world.yields == statuses.count("yielded")


def test_the_team_world_passes_gymnasiums_checker():
    world = TeamHouseWorld(load_scene(ROOM, robots=2), 2, team_channel=True)
    check_env(world, skip_render_check=True)
    obs, info = world.reset(seed=0)
    assert obs.shape[0] == 4 and obs[3].sum() >= 1.0  # the other robot in the team channel
    assert obs[1].ravel()[info["robot_cell"]] == 1.0 and info["robot_cells"].shape == (2,)
    seat = world.observation_of(1)
    assert seat[1].ravel()[info["robot_cells"][1]] == 1.0


def test_one_robot_is_the_house_world_of_before():
    """A scene loaded for one robot is the one-robot scene, and ``--robots 1`` is that world."""
    one, default = load_scene(ROOM, robots=1), load_scene(ROOM)
    assert one.mjcf_xml == default.mjcf_xml and len(one.robots) == 1
    one_robot, before = run_cli("--robots", "1"), run_cli()
    assert one_robot.returncode == before.returncode == 0, one_robot.stderr
    assert one_robot.stdout == before.stdout and "per_robot" not in json.loads(before.stdout)


def test_hostile_team_setups_are_refused():
    with pytest.raises(TeamError, match="at least 2 robots"):
        TeamHouseWorld(load_scene(ROOM, robots=1), 1)
    with pytest.raises(TeamError, match="robots=3"):
        TeamHouseWorld(load_scene(ROOM, robots=2), 3)
    world = TeamHouseWorld(load_scene(ROOM, robots=2), 2)
    free = int(np.flatnonzero(world.goal_mask())[0])
    next_door = free + 1
    for starts, fragment in [
        ([free, free], "repeat"),
        ([free], "1 start cells for 2 robots"),
        ([free, 0], "not free"),
        ([free, next_door], "overlap"),
    ]:
        with pytest.raises(TeamError, match=fragment):
            world.reset(seed=0, options={"start_cells": starts})
    assert isinstance(world, HouseWorld)


def run_cli(*args, agent="adt-greedy"):
    return subprocess.run([sys.executable, "-m", "csweep_mj.cli", "house", "eval", "--scene",
                           str(ROOM), "--agent", agent, "--duration-s", "60", "--json", *args],
                          capture_output=True, text=True, check=False)


def test_a_team_house_eval_reports_each_robots_share():
    done = run_cli("--robots", "2")
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["robots"] == 2 and len(result["per_robot"]) == 2
    assert sum(r["detections"] for r in result["per_robot"]) == result["detections"]
    assert result["robot_contacts"] == 0


@pytest.mark.parametrize("args, fragment", [
    (["--robots", "0"], "positive integer"),
    (["--robots", "2", "--world", "model", "--record", "team.mcap"], "run it under physics"),
    (["--robots", "2", "--start", "0,0"], "1 starts for 2 robots"),
    (["--robots", "2", "--start", "1,1;1,1"], "repeat"),
    (["--robots", "2", "--start", "1,1;1.3,1"], "overlap"),
    (["--robots", "2", "--world", "model", "--live", "8765"], "shown live"),
    (["--team-channel"], "--team-channel needs a team"),
])
def test_hostile_team_house_flags_give_one_line_and_exit_2(args, fragment):
    done = run_cli(*args)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert fragment in done.stderr
    assert not (Path.cwd() / "team.mcap").exists()


def test_an_agent_without_a_team_version_is_refused_for_a_team():
    done = run_cli("--robots", "2", agent="random")
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert "no team version" in done.stderr


def test_a_team_recording_has_each_robots_topics_and_its_image_a_colour_per_robot(tmp_path):
    record, image = tmp_path / "team.mcap", tmp_path / "team.png"
    done = run_cli("--robots", "2", "--record", str(record), "--image", str(image))
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    recording = read_recording(record)
    assert len(recording.team) == 1 and len(recording.tracks) == 2
    assert {"/robot/pose", "/robot1/pose", "/robot1/plan", "/robot1/goal"} <= set(
        recording.message_counts)
    for track, share in zip(recording.tracks, result["per_robot"], strict=True):
        assert track.goal_t_s.size == share["decisions"]  # one /goal per decision
        driven_m = np.sum(np.hypot(*np.diff(track.pose_xy_m, axis=0).T))
        assert driven_m == pytest.approx(share["distance_m"], rel=0.05)
    rgb = cv2.cvtColor(cv2.imread(str(image)), cv2.COLOR_BGR2RGB)
    for colour in TEAM_RGB[:2]:  # robot 0's path and robot 1's, each in its colour
        assert np.all(rgb == colour, axis=2).sum() > 200
    movie = tmp_path / "team.mp4"
    config = RenderConfig(width_px=256, height_px=256, video_fps=5.0, video_duration_s=1.0)
    assert write_video(recording, movie, config=config) == 5
    capture = cv2.VideoCapture(str(movie))
    frames = [capture.read()[1] for _ in range(5)]
    last = cv2.cvtColor(frames[-1], cv2.COLOR_BGR2RGB).astype(int)
    red = np.abs(last - np.array(TEAM_RGB[1])).sum(axis=2) < 60  # robot 1's path, lossy mp4v
    assert red.sum() > 15  # robot 0 alone in red: 2 pixels


def test_the_furniture_experiment_runs_a_team(tmp_path):
    done = subprocess.run([sys.executable, "-m", "csweep_mj.cli", "house", "furniture",
                           "--scene", "empty_room_cubicle", "--poses=-3,3,0", "--agents",
                           "adt-greedy", "--seeds", "0", "--duration-s", "60", "--robots", "2",
                           "--out-dir", str(tmp_path / "out"), "--workers", "1"],
                          capture_output=True, text=True, check=False)
    assert done.returncode == 0, done.stderr
    results = json.loads((tmp_path / "out" / "results.json").read_text())
    (run,) = results["runs"]
    assert run["robots"] == 2 and len(run["per_robot"]) == 2 and run["robot_contacts"] == 0
    assert len(read_recording(run["recording"]).tracks) == 2
    assert (tmp_path / "out" / "figure4.png").stat().st_size > 0


def test_gymnasium_makes_a_house_team_and_vectorises_it():
    import gymnasium

    import csweep_mj  # noqa: F401 (registers the ids)

    env = gymnasium.make("csweep/House-v0", scene=str(ROOM), robots=2, time_limit_s=30)
    _, info = env.reset(seed=0)
    assert info["robot"] == 0 and info["robot_cells"].shape == (2,)
    steps = 0
    while True:
        _, _, terminated, truncated, info = env.step(env.action_space.sample(
            mask=info["action_mask"]))
        steps += 1
        assert not terminated
        if truncated:
            break
    assert info["time_s"] == 30.0 and steps >= 2
    vec = gymnasium.make_vec("csweep/House-v0", num_envs=2, vectorization_mode="sync",
                             scene=str(ROOM), robots=2)
    vec.reset(seed=0)
    for _ in range(3):
        _, _, _, _, infos = vec.step(vec.action_space.sample())
    assert infos["robot_cells"].shape == (2, 2)
