"""Noisy house drives (the paper's Gazebo actions): wheel-speed noise and stops midway."""

import json
import math
import subprocess
import sys

import pytest

from csweep_mj.core.evaluation import evaluate
from csweep_mj.sim.house_agents import make_house_agent
from csweep_mj.sim.house_env import HouseConfig, HouseError, HouseWorld
from csweep_mj.sim.scene import SCENES_DIR, load_scene

START_XY_M = (-7.5, 2.0)
GOAL_XY_M = (-3.0, 2.0)


def house(config=None, scene="house_default.xml"):
    return HouseWorld(load_scene(SCENES_DIR / scene), config)


def one_drive(config, seed):
    """The info of one drive from ``START_XY_M`` to ``GOAL_XY_M`` and the robot's distance from
    the goal after it."""
    world = house(config)
    world.reset(seed=seed, options={"start_xy_m": START_XY_M})
    *_, info = world.step(world.cell_of(*GOAL_XY_M))
    x_m, y_m, _ = world.robot_xy_yaw()
    return info, math.hypot(x_m - GOAL_XY_M[0], y_m - GOAL_XY_M[1])


def noisy_run(config, seed):
    """What a minute of the random agent gives: its measure, the robot's final pose, distance
    driven, failures and collisions."""
    world = house(config)
    measure = evaluate(world, make_house_agent("random", world, seed=seed), seed=seed, steps_s=60)
    return measure, world.robot_xy_yaw(), world.distance_m, world.failures, world.collisions


def test_same_seed_gives_the_same_noisy_run_and_another_seed_another():
    config = HouseConfig(wheel_speed_noise=0.1, stop_midway_prob=0.3)
    assert noisy_run(config, seed=2) == noisy_run(config, seed=2)
    assert noisy_run(config, seed=2)[1] != noisy_run(config, seed=3)[1]


def test_wheel_noise_changes_how_long_the_same_drive_takes():
    noisy = HouseConfig(wheel_speed_noise=0.1)
    for seed in range(3):
        exact, _ = one_drive(HouseConfig(), seed)
        varied, distance_m = one_drive(noisy, seed)
        assert varied["status"] == "arrived" and distance_m < 0.3
        assert varied["duration_s"] != exact["duration_s"]
    durations = {one_drive(noisy, seed)[0]["duration_s"] for seed in range(3)}
    assert len(durations) == 3


def test_a_constant_wheel_error_per_drive_also_varies_the_duration():
    constant = HouseConfig(wheel_speed_noise=0.1, wheel_noise_correlation_s=math.inf)
    exact, _ = one_drive(HouseConfig(), seed=0)
    varied, _ = one_drive(constant, seed=0)
    assert varied["status"] == "arrived" and varied["duration_s"] != exact["duration_s"]


def test_a_stop_probability_of_one_stops_every_drive_short_of_its_goal():
    config = HouseConfig(stop_midway_prob=1.0)
    start_distance_m = math.dist(START_XY_M, GOAL_XY_M)
    for seed in range(5):
        info, distance_m = one_drive(config, seed)
        assert info["status"] == "stopped" and info["failures"] == 1
        assert 0.1 < distance_m < start_distance_m


def test_noise_off_draws_nothing_and_gives_the_run_from_before_the_noise():
    off = HouseConfig(wheel_speed_noise=0.0, stop_midway_prob=0.0)
    world = house(off, "empty_room_cubicle.xml")
    measure = evaluate(world, make_house_agent("coverage", world, seed=0), seed=0, steps_s=300)
    assert world.np_random.bit_generator.seed_seq.n_children_spawned == 0
    # `csweep house eval --agent coverage --scene assets/scenes/empty_room_cubicle.xml
    # --duration-s 300 --seed 0 --json` at commit 942f5f3, before the noise existed, with
    # `Costmap.inflated` and `HouseWorld._plan` (and the default radius) replaced by today's.
    assert (measure.decisions, measure.detections, measure.events_total) == (24, 7, 9)
    assert measure.adt == 54.77777777777778
    assert world.distance_m == 139.90513119170168
    assert (world.failures, world.collisions) == (0, 0)


@pytest.mark.parametrize(
    "options",
    [
        {"wheel_speed_noise": -0.1},
        {"wheel_speed_noise": math.nan},
        {"stop_midway_prob": 1.5},
        {"stop_midway_prob": math.inf},
        {"wheel_noise_correlation_s": 0.0},
    ],
)
def test_bad_noise_settings_are_refused(options):
    with pytest.raises(HouseError, match=next(iter(options))):
        HouseConfig(**options)


def run_cli(args):
    return subprocess.run([sys.executable, "-m", "csweep_mj.cli", *args],
                          capture_output=True, text=True, check=False)


def test_house_eval_with_stop_prob_one_fails_every_drive():
    done = run_cli(["house", "eval", "--agent", "coverage", "--scene",
                    str(SCENES_DIR / "empty_room_cubicle.xml"), "--duration-s", "60",
                    "--wheel-noise", "0.05", "--stop-prob", "1", "--json"])
    assert done.returncode == 0, done.stderr
    result = json.loads(done.stdout)
    assert result["failures"] >= 1 and result["sim_time_s"] == 60


@pytest.mark.parametrize(
    ("flag", "value"),
    [("--wheel-noise", "nan"), ("--wheel-noise", "-0.1"), ("--stop-prob", "1.5"),
     ("--stop-prob", "inf"), ("--stop-prob", "often")],
)
def test_bad_noise_flags_give_one_line_and_exit_2(flag, value):
    done = run_cli(["house", "eval", "--agent", "random", "--scene",
                    str(SCENES_DIR / "house_default.xml"), "--duration-s", "10",
                    f"{flag}={value}"])
    assert done.returncode == 2 and done.stdout == ""
    assert done.stderr.count("\n") == 1 and flag in done.stderr, done.stderr
    assert done.stderr.startswith("csweep: error:")
