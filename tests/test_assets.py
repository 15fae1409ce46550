"""The shipped MJCF assets: every scene compiles and runs cleanly, and the robot drives as built."""

import math

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csweep_mj.paths import ASSETS_DIR
from csweep_mj.sim.robot import RobotPhysics
from csweep_mj.sim.scene import (
    CUBICLE_XML,
    ROBOT_XML,
    SCENES_DIR,
    Scene,
    check_robot,
    load_scene,
    reset_scene,
    scene_files,
)

MODEL_FILES = [
    ASSETS_DIR / "house" / "house.xml",
    ASSETS_DIR / "house" / "empty_room.xml",
    CUBICLE_XML,
    ROBOT_XML,
]
EMPTY_ROOM = SCENES_DIR / "empty_room_cubicle.xml"


@pytest.fixture(scope="module")
def empty_room() -> Scene:
    """One empty-room scene, for tests that only write controls."""
    return load_scene(EMPTY_ROOM)


def _warning_counts(data: mujoco.MjData) -> dict[str, int]:
    """MuJoCo's warning counters that are non-zero, by warning name."""
    return {
        mujoco.mjtWarning(i).name: int(data.warning[i].number)
        for i in range(len(data.warning))
        if data.warning[i].number > 0
    }


def _step_s(scene: Scene, seconds: float) -> None:
    """Step the scene for ``seconds`` of simulated time, checking the robot after every step."""
    for _ in range(round(seconds / scene.model.opt.timestep)):
        mujoco.mj_step(scene.model, scene.data)
        check_robot(scene)


def test_there_are_the_scenes_the_issue_asks_for():
    names = {path.name for path in scene_files()}
    assert {"house_default.xml", "empty_room_cubicle.xml"} <= names
    assert {f"house_cubicle_{c}.xml" for c in "abcd"} <= names


def test_every_scene_is_listed_in_the_scenes_readme():
    readme = (SCENES_DIR / "README.md").read_text()
    missing = [path.name for path in scene_files() if path.name not in readme]
    assert missing == []


@pytest.mark.parametrize("path", MODEL_FILES + scene_files(), ids=lambda p: p.name)
def test_mjcf_file_compiles_on_its_own_and_steps_one_second_without_warnings(path):
    model = mujoco.MjModel.from_xml_path(str(path))
    data = mujoco.MjData(model)
    mujoco.mj_step(model, data, nstep=round(1.0 / model.opt.timestep))
    assert _warning_counts(data) == {}


@pytest.mark.parametrize(
    "path", [p for p in MODEL_FILES if p != CUBICLE_XML] + scene_files(), ids=lambda p: p.name
)
def test_every_simulated_model_uses_implicitfast_at_5_ms(path):
    model = mujoco.MjModel.from_xml_path(str(path))
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert model.opt.timestep == pytest.approx(0.005)


@pytest.mark.parametrize("path", scene_files(), ids=lambda p: p.name)
def test_composed_scene_steps_one_second_without_warnings_and_the_idle_robot_stays_put(path):
    scene = load_scene(path)
    start = scene.robot.pose(scene.data)
    _step_s(scene, 1.0)
    assert _warning_counts(scene.data) == {}
    end = scene.robot.pose(scene.data)
    assert math.hypot(end[0] - start[0], end[1] - start[1]) < 1e-3
    assert not scene.robot.is_colliding(scene.data)


@pytest.mark.parametrize("path", scene_files(), ids=lambda p: p.name)
def test_composed_scene_runs_a_driving_robot_without_warnings(path):
    scene = load_scene(path)
    scene.robot.set_wheel_speeds(scene.data, 4.0, 8.0)  # a tight left circle around the start
    _step_s(scene, 1.0)
    assert _warning_counts(scene.data) == {}


@pytest.mark.parametrize("path", [p for p in MODEL_FILES if p != ROBOT_XML], ids=lambda p: p.name)
def test_every_house_and_cubicle_geom_is_either_visual_or_collision(path):
    model = mujoco.MjModel.from_xml_path(str(path))
    floor = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    collides = (model.geom_contype != 0) | (model.geom_conaffinity != 0)
    for geom in range(model.ngeom):
        if geom == floor:
            continue
        assert model.geom_group[geom] == (3 if collides[geom] else 2), geom


def test_robot_geoms_are_visual_or_collision_and_only_round_ones_touch_the_floor():
    scene = load_scene(EMPTY_ROOM)
    model = scene.model
    for geom in scene.robot.geom_ids:
        collides = model.geom_contype[geom] != 0 or model.geom_conaffinity[geom] != 0
        assert model.geom_group[geom] == (3 if collides else 2)
    touching = {
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g))
        for pair in scene.data.contact.geom[: scene.data.ncon]
        for g in pair
        if g != scene.robot.floor_geom_id
    }
    assert touching == {"left_wheel_tire", "right_wheel_tire", "caster"}


def test_robot_is_about_half_a_metre_across_and_its_constants_are_read_from_the_model():
    scene = load_scene(EMPTY_ROOM)
    robot = scene.robot
    lo = scene.data.geom_xpos[robot.geom_ids, :2] - scene.model.geom_rbound[robot.geom_ids, None]
    hi = scene.data.geom_xpos[robot.geom_ids, :2] + scene.model.geom_rbound[robot.geom_ids, None]
    assert 0.45 <= float(np.max(hi - lo)) <= 0.6
    model = scene.model
    left = model.actuator("left_wheel")
    assert robot.max_wheel_speed_radps == pytest.approx(left.ctrlrange[1])
    assert robot.wheel_radius_m == pytest.approx(model.geom("left_wheel_tire").size[0])
    wheel_y = model.body("left_wheel_link").pos[1] - model.body("right_wheel_link").pos[1]
    assert robot.track_width_m == pytest.approx(wheel_y)


def test_robot_constants_follow_an_edited_robot_model():
    spec = mujoco.MjSpec.from_file(str(ROBOT_XML))
    spec.worldbody.add_geom(name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[5, 5, 0.1])
    for name in ("left_wheel_tire", "right_wheel_tire"):
        spec.geom(name).size[0] = 0.1
    spec.body("left_wheel_link").pos[1] = 0.2
    spec.body("right_wheel_link").pos[1] = -0.2
    for name in ("left_wheel", "right_wheel"):
        spec.actuator(name).ctrlrange = [-5.0, 7.0]
    robot = RobotPhysics(spec.compile())
    assert robot.wheel_radius_m == pytest.approx(0.1)
    assert robot.track_width_m == pytest.approx(0.4)
    assert robot.max_wheel_speed_radps == pytest.approx(5.0)
    assert robot.max_speed_mps == pytest.approx(0.5)


def test_equal_wheel_speeds_drive_it_straight_forward_the_expected_distance():
    scene = load_scene(EMPTY_ROOM)  # starts at (0, -6) facing +y, 13 m of free floor ahead
    robot, data = scene.robot, scene.data
    wheel_radps = 8.0
    robot.set_wheel_speeds(data, wheel_radps, wheel_radps)
    _step_s(scene, 1.0)  # accelerate to cruise
    x0, y0, yaw0 = robot.pose(data)
    _step_s(scene, 2.0)
    x1, y1, yaw1 = robot.pose(data)
    expected_m = wheel_radps * robot.wheel_radius_m * 2.0
    assert y1 - y0 == pytest.approx(expected_m, rel=0.02)
    assert abs(x1 - x0) < 0.01
    assert abs(yaw1 - yaw0) < math.radians(0.5)
    assert robot.wheel_speeds(data) == pytest.approx((wheel_radps, wheel_radps), rel=0.01)
    assert robot.tilt_deg(data) < 2.0


def test_opposite_wheel_speeds_turn_it_in_place_at_the_expected_rate():
    scene = load_scene(EMPTY_ROOM)
    robot, data = scene.robot, scene.data
    wheel_radps = 4.0
    robot.set_wheel_speeds(data, -wheel_radps, wheel_radps)  # counter-clockwise
    _step_s(scene, 1.0)
    x0, y0, yaw0 = robot.pose(data)
    _step_s(scene, 1.0)
    x1, y1, yaw1 = robot.pose(data)
    turned_rad = (yaw1 - yaw0) % (2 * math.pi)
    expected_rad = 2 * wheel_radps * robot.wheel_radius_m / robot.track_width_m
    assert turned_rad == pytest.approx(expected_rad, rel=0.05)
    assert math.hypot(x1 - x0, y1 - y0) < 0.03
    assert robot.tilt_deg(data) < 2.0


def test_full_speed_start_stop_and_reverse_keep_it_upright_on_the_floor():
    scene = load_scene(EMPTY_ROOM)
    robot, data = scene.robot, scene.data
    top = robot.max_wheel_speed_radps
    max_tilt_deg = 0.0
    for left, right, seconds in [(top, top, 2.0), (-top, -top, 1.0), (top, -top, 1.0), (0, 0, 1)]:
        robot.set_wheel_speeds(data, left, right)
        for _ in range(round(seconds / scene.model.opt.timestep)):
            mujoco.mj_step(scene.model, data)
            check_robot(scene)
            max_tilt_deg = max(max_tilt_deg, robot.tilt_deg(data))
    assert max_tilt_deg < 5.0
    assert abs(robot.base_height_m(data)) < 0.005
    assert robot.wheel_speeds(data) == pytest.approx((0.0, 0.0), abs=1e-3)


def test_driving_into_a_wall_is_reported_as_a_collision_with_that_wall():
    scene = load_scene(EMPTY_ROOM, start_xy_m=(0.0, 6.9), start_yaw_rad=math.pi / 2)
    robot, data = scene.robot, scene.data
    assert not robot.is_colliding(data)
    robot.set_wheel_speeds(data, 6.0, 6.0)
    _step_s(scene, 2.0)  # 0.35 m to the wall at 0.45 m/s
    assert robot.is_colliding(data)
    assert ("chassis", "wall_north") in robot.collisions(data)
    _, y_m, _ = robot.pose(data)
    assert y_m == pytest.approx(7.5 - 0.25, abs=0.02)  # pressed against the wall's inner face


@settings(max_examples=60, deadline=None)
@given(
    left=st.floats(-1e3, 1e3, allow_nan=False),
    right=st.floats(-1e3, 1e3, allow_nan=False),
)
def test_wheel_commands_are_clipped_to_the_actuator_ctrlrange(empty_room, left, right):
    scene = empty_room
    top = scene.robot.max_wheel_speed_radps
    scene.robot.set_wheel_speeds(scene.data, left, right)
    assert scene.data.ctrl[scene.model.actuator("left_wheel").id] == np.clip(left, -top, top)
    assert scene.data.ctrl[scene.model.actuator("right_wheel").id] == np.clip(right, -top, top)


@settings(max_examples=40, deadline=None)
@given(yaw=st.floats(-10.0, 10.0, allow_nan=False))
def test_pose_reports_the_heading_the_robot_was_placed_with(yaw):
    scene = load_scene(EMPTY_ROOM, start_xy_m=(1.0, -2.0), start_yaw_rad=yaw)
    x_m, y_m, yaw_rad = scene.robot.pose(scene.data)
    assert (x_m, y_m) == pytest.approx((1.0, -2.0), abs=1e-9)
    assert -math.pi <= yaw_rad <= math.pi
    assert math.cos(yaw_rad - yaw) == pytest.approx(1.0, abs=1e-9)


def test_same_commands_give_bit_identical_trajectories():
    runs = []
    for _ in range(2):
        scene = load_scene(SCENES_DIR / "house_default.xml")
        scene.robot.set_wheel_speeds(scene.data, 5.0, 9.0)
        mujoco.mj_step(scene.model, scene.data, nstep=400)
        runs.append(scene.data.qpos.copy())
        reset_scene(scene)
        scene.robot.set_wheel_speeds(scene.data, 5.0, 9.0)
        mujoco.mj_step(scene.model, scene.data, nstep=400)
        runs.append(scene.data.qpos.copy())
    assert all(np.array_equal(runs[0], run) for run in runs[1:])
