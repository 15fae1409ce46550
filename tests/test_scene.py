"""Scene composition: robot and cubicle added, cubicle moved and checked, sources, bad input."""

import math
import warnings
from pathlib import Path

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csweep_mj.sim.robot import RobotError
from csweep_mj.sim.scene import (
    SCENES_DIR,
    FloorExtent,
    Pose2D,
    Scene,
    SceneError,
    check_robot,
    cubicle_pose,
    event_sources,
    load_scene,
    reset_scene,
    set_cubicle_pose,
)

DATA_DIR = Path(__file__).parent / "data"
OTHER_HOUSE = DATA_DIR / "other_house.xml"
HOUSE_DEFAULT = SCENES_DIR / "house_default.xml"
DESK_SOURCE_LOCAL_M = np.array([0.0, 0.85, 0.76])  # where the scenes put the desk's source


def _write(tmp_path: Path, worldbody: str, extra: str = "") -> Path:
    """A small scene file: a 10 m x 10 m floor at the origin plus the given MJCF."""
    path = tmp_path / "scene.xml"
    path.write_text(
        "<mujoco><worldbody>"
        '<geom name="floor" type="plane" size="5 5 0.1"/>'
        f"{worldbody}</worldbody>{extra}</mujoco>"
    )
    return path


def _rot_z(yaw_rad: float) -> np.ndarray:
    """(3, 3) rotation about +z."""
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def _footprint_corners(scene: Scene, geom_id: int) -> np.ndarray:
    """(4, 2) world xy corners of a z-rotated box geom's footprint."""
    assert scene.model.geom_type[geom_id] == mujoco.mjtGeom.mjGEOM_BOX
    half_x, half_y = scene.model.geom_size[geom_id, :2]
    rot = scene.data.geom_xmat[geom_id].reshape(3, 3)[:2, :2]
    local = np.array([[-half_x, -half_y], [half_x, -half_y], [half_x, half_y], [-half_x, half_y]])
    return scene.data.geom_xpos[geom_id, :2] + local @ rot.T


def _footprints_overlap(a: np.ndarray, b: np.ndarray, tol_m: float = 1e-3) -> bool:
    """Separating-axis test of two convex quadrilaterals, allowing ``tol_m`` of penetration."""
    for corners in (a, b):
        for k in range(4):
            edge = corners[(k + 1) % 4] - corners[k]
            axis = np.array([-edge[1], edge[0]]) / np.linalg.norm(edge)
            pa, pb = a @ axis, b @ axis
            if pa.max() <= pb.min() + tol_m or pb.max() <= pa.min() + tol_m:
                return False
    return True


def _sources_by_name(scene: Scene) -> dict:
    return {source.name: source for source in event_sources(scene)}


@pytest.fixture(scope="module")
def house() -> Scene:
    """The default house scene, shared by tests that restore the cubicle after moving it."""
    return load_scene(HOUSE_DEFAULT)


def test_default_house_has_its_cubicle_as_a_mocap_body_and_the_robot_at_robot_start(house):
    model = house.model
    assert house.cubicle_body_id is not None
    assert model.body_mocapid[house.cubicle_body_id] >= 0
    assert not house.cubicle_added
    assert cubicle_pose(house) == pytest.approx((-7.5, 7.5, 0.0))
    assert house.robot.pose(house.data) == pytest.approx((-7.5, 1.5, math.pi / 2))
    assert house.floor_extent_m == FloorExtent(-15.0, 15.0, -15.0, 15.0)
    assert model.opt.integrator == mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    assert model.opt.timestep == pytest.approx(0.005)


def test_cubicle_placement_moves_the_cubicle_geoms_and_its_sources_but_not_fixed_ones():
    pose = Pose2D(-11.0, 11.0, math.pi / 2)
    scene = load_scene(HOUSE_DEFAULT, cubicle_pose=pose)
    assert cubicle_pose(scene) == pytest.approx(pose)
    # Independent check: MuJoCo's own forward kinematics of the desk geom.
    mujoco.mj_forward(scene.model, scene.data)
    desk_centre_local = np.array([0.0, 0.85, 0.375])
    expected = np.array([pose.x_m, pose.y_m, 0.0]) + _rot_z(pose.yaw_rad) @ desk_centre_local
    np.testing.assert_allclose(scene.data.geom("cubicle/desk").xpos, expected, atol=1e-9)
    sources = _sources_by_name(scene)
    desk = sources["event_source_desk"]
    assert desk.on_cubicle and desk.period_s == 10.0 and desk.rate_per_s is None
    want = np.array([pose.x_m, pose.y_m, 0.0]) + _rot_z(pose.yaw_rad) @ DESK_SOURCE_LOCAL_M
    np.testing.assert_allclose(desk.position_m, want, atol=1e-9)
    np.testing.assert_allclose(desk.position_m, scene.data.site("event_source_desk").xpos)
    fixed = sources["event_source_fixed"]
    assert not fixed.on_cubicle and fixed.rate_per_s == 0.05 and fixed.period_s is None
    assert fixed.position_m == pytest.approx((-3.0, 12.5, 0.05))


@settings(max_examples=40, deadline=None)
@given(
    x_m=st.floats(-16.0, 2.0),
    y_m=st.floats(-1.0, 16.0),
    yaw_rad=st.floats(-math.pi, math.pi),
)
def test_set_cubicle_pose_either_moves_it_exactly_there_or_leaves_it_in_place(
    house, x_m, y_m, yaw_rad
):
    before = cubicle_pose(house)
    desk_before = _sources_by_name(house)["event_source_desk"].position_m
    try:
        set_cubicle_pose(house, (x_m, y_m, yaw_rad))
    except SceneError as error:
        assert "\n" not in str(error)
        assert cubicle_pose(house) == before
        assert _sources_by_name(house)["event_source_desk"].position_m == desk_before
        return
    try:
        after = cubicle_pose(house)
        assert (after.x_m, after.y_m) == pytest.approx((x_m, y_m), abs=1e-12)
        assert math.cos(after.yaw_rad - yaw_rad) == pytest.approx(1.0, abs=1e-12)
        # Independent check of an accepted pose: rectangle corners and separating axes.
        mujoco.mj_kinematics(house.model, house.data)
        for geom in house.cubicle_geom_ids:
            corners = _footprint_corners(house, int(geom))
            assert np.all(np.abs(corners) <= 15.0 + 1e-3)
            for wall in house.static_geom_ids:
                assert not _footprints_overlap(corners, _footprint_corners(house, int(wall)))
    finally:
        set_cubicle_pose(house, before)


def test_a_moved_cubicle_stays_put_across_resets():
    scene = load_scene(HOUSE_DEFAULT)
    set_cubicle_pose(scene, (-4.0, 4.0, math.pi))
    mujoco.mj_step(scene.model, scene.data, nstep=10)
    reset_scene(scene)
    assert cubicle_pose(scene) == pytest.approx((-4.0, 4.0, math.pi))
    assert scene.data.time == 0.0
    assert scene.robot.pose(scene.data) == pytest.approx((-7.5, 1.5, math.pi / 2))


@pytest.mark.parametrize(
    ("pose", "fragment"),
    [
        ((-7.5, 0.0, 0.0), "overlaps the static geom 'corridor_n_west'"),
        ((-0.5, 7.5, 0.3), "overlaps the static geom 'open_room_e_south'"),
        ((-14.5, 8.0, 0.0), "outside the floor (x in [-15, 15] m, y in [-15, 15] m)"),
        ((40.0, 7.5, 0.0), "outside the floor"),
        ((-7.5 + 1.225, 1.5, 0.0), "overlaps the robot"),  # left panel through the robot
        ((6.0, 11.0, 0.0), "overlaps the static geom 'dining_table'"),
    ],
)
def test_cubicle_on_a_wall_outside_the_house_or_on_the_robot_raises_one_line(pose, fragment):
    with pytest.raises(SceneError) as caught:
        load_scene(HOUSE_DEFAULT, cubicle_pose=pose)
    assert fragment in str(caught.value)
    assert "\n" not in str(caught.value)


def test_scene_file_whose_own_cubicle_overlaps_a_wall_is_rejected(tmp_path):
    path = _write(
        tmp_path,
        '<geom name="wall" type="box" pos="2 0 0.5" size="0.1 5 0.5"/>'
        '<body name="cubicle" pos="1.5 0 0"><geom type="box" size="1 1 0.5" pos="0 0 0.5"/></body>',
    )
    with pytest.raises(SceneError, match="the cubicle overlaps the static geom 'wall'"):
        load_scene(path, start_xy_m=(-3.0, 0.0))


@pytest.mark.parametrize(
    ("text", "fragment"),
    [
        ("<mujoco><worldbody><geom type='boxx'/></worldbody></mujoco>", "invalid keyword: 'boxx'"),
        ("<mujoco><worldbody><geom type='box'/></worldbody>", "XML parse error"),
        (
            "<mujoco><worldbody><geom name='floor' type='plane' size='1 1 1'/>"
            "<geom type='box' size='1 1 1' material='nope'/></worldbody></mujoco>",
            "material 'nope' not found",
        ),
    ],
)
def test_scene_file_that_does_not_parse_or_compile_raises_with_mujocos_message(
    tmp_path, text, fragment
):
    path = tmp_path / "bad.xml"
    path.write_text(text)
    with pytest.raises(SceneError) as caught:
        load_scene(path)
    message = str(caught.value)
    assert fragment in message
    assert message.startswith("bad.xml: ")
    assert "\n" not in message


def test_missing_scene_file_raises(tmp_path):
    with pytest.raises(SceneError, match="scene file not found"):
        load_scene(tmp_path / "nowhere.xml")


@pytest.mark.parametrize(
    ("worldbody", "fragment"),
    [
        ('<body name="robot"><freejoint/><geom size="0.1"/></body>', "already has a body named"),
        (
            '<body name="cubicle"><freejoint/><geom type="box" size="1 1 1"/></body>',
            "'cubicle' must have no joints",
        ),
        (
            '<body name="holder">'
            '<body name="cubicle"><geom type="box" size="1 1 1"/></body></body>',
            "'cubicle' must be a child of the worldbody",
        ),
    ],
)
def test_a_scene_with_a_robot_or_a_jointed_or_nested_cubicle_is_rejected(
    tmp_path, worldbody, fragment
):
    with pytest.raises(SceneError, match=fragment):
        load_scene(_write(tmp_path, worldbody), start_xy_m=(-3.0, -3.0))


@pytest.mark.parametrize("pose", [(1.0, 2.0), (1.0, 2.0, 3.0, 4.0), (0.0, math.nan, 0.0)])
def test_a_cubicle_pose_that_is_not_three_finite_numbers_is_rejected(house, pose):
    before = cubicle_pose(house)
    with pytest.raises(SceneError, match="three finite numbers"):
        set_cubicle_pose(house, pose)
    assert cubicle_pose(house) == before


def test_a_cubicle_without_collision_geoms_is_rejected(tmp_path):
    path = _write(
        tmp_path,
        '<body name="cubicle"><geom type="box" size="1 1 1" contype="0" conaffinity="0"/></body>',
    )
    with pytest.raises(SceneError, match="'cubicle' has no collision geom"):
        load_scene(path, start_xy_m=(-3.0, -3.0))


def test_a_house_without_a_floor_plane_is_rejected(tmp_path):
    path = tmp_path / "nofloor.xml"
    path.write_text("<mujoco><worldbody><geom type='box' size='1 1 1'/></worldbody></mujoco>")
    with pytest.raises(SceneError, match="has no floor"):
        load_scene(path)


@pytest.mark.parametrize(
    ("start_xy_m", "fragment"),
    [((2.0, 0.1), "overlaps the static geom 'wall'"), ((9.0, 0.0), "is off the floor")],
)
def test_robot_start_on_a_wall_or_off_the_floor_is_rejected(tmp_path, start_xy_m, fragment):
    path = _write(tmp_path, '<geom name="wall" type="box" pos="2 0 0.5" size="0.1 5 0.5"/>')
    with pytest.raises(SceneError, match=fragment):
        load_scene(path, start_xy_m=start_xy_m)


def test_a_house_the_project_has_never_seen_composes_with_the_robot_and_a_cubicle():
    scene = load_scene(OTHER_HOUSE, start_xy_m=(35.0, -7.0), start_yaw_rad=0.3)
    model = scene.model
    # Floor: finite, centred at (40, -10), unnamed in the file and named by the loader.
    assert scene.floor_extent_m == FloorExtent(32.0, 48.0, -15.0, -5.0)
    assert model.geom("floor").type == mujoco.mjtGeom.mjGEOM_PLANE
    assert model.body("robot").id == scene.robot.body_id
    assert model.actuator("left_wheel").id >= 0 and model.actuator("right_wheel").id >= 0
    assert scene.robot.pose(scene.data) == pytest.approx((35.0, -7.0, 0.3))
    assert scene.cubicle_body_id is None and cubicle_pose(scene) is None
    assert event_sources(scene) == []
    names = {
        mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_GEOM, int(g)) for g in scene.static_geom_ids
    }
    assert {"outer_n", "split_x_north", "slanted_wall", "pillar", "table"} <= names
    with pytest.raises(SceneError, match="has no cubicle to move"):
        set_cubicle_pose(scene, (40.5, -12.5, 0.0))

    with_cubicle = load_scene(OTHER_HOUSE, start_xy_m=(35.0, -7.0), cubicle_pose=(40.5, -12.5, 0.0))
    assert with_cubicle.cubicle_added
    assert cubicle_pose(with_cubicle) == pytest.approx((40.5, -12.5, 0.0))
    assert with_cubicle.cubicle_geom_ids.size == 4
    assert with_cubicle.model.geom("cubicle/desk").id in with_cubicle.cubicle_geom_ids
    with pytest.raises(SceneError, match="overlaps the static geom 'slanted_wall'"):
        set_cubicle_pose(with_cubicle, (44.0, -12.5, 0.2))
    with pytest.raises(SceneError, match="outside the floor"):
        set_cubicle_pose(with_cubicle, (47.5, -7.0, 0.0))

    with_cubicle.robot.set_wheel_speeds(with_cubicle.data, 3.0, 3.0)
    for _ in range(200):
        mujoco.mj_step(with_cubicle.model, with_cubicle.data)
        check_robot(with_cubicle)
    assert all(w.number == 0 for w in with_cubicle.data.warning)


def test_infinite_floor_takes_the_bounding_box_of_the_static_geoms(tmp_path):
    path = tmp_path / "infinite.xml"
    path.write_text(
        "<mujoco><worldbody><geom name='floor' type='plane' size='0 0 1'/>"
        "<geom type='box' pos='3 1 0.5' size='0.1 4 0.5'/>"
        "<geom type='box' pos='-2 0 0.5' size='0.1 2 0.5' euler='0 0 90'/>"
        "<geom type='box' pos='0 9 0.5' size='1 1 1' contype='0' conaffinity='0'/>"
        "</worldbody></mujoco>"
    )
    scene = load_scene(path)
    # Walls: x in [2.9, 3.1], y in [-3, 5]; the rotated one x in [-4, 0], y in [-0.1, 0.1]; the
    # visual-only box does not count.
    extent = scene.floor_extent_m
    assert (extent.x_min_m, extent.x_max_m) == pytest.approx((-4.0, 3.1))
    assert (extent.y_min_m, extent.y_max_m) == pytest.approx((-3.0, 5.0))
    # The extent's centre (-0.45, 1.0) is free: the start is the centre of a cell touching it.
    assert scene.robot.pose(scene.data)[:2] == pytest.approx((-0.45, 1.0), abs=0.051)


def test_default_start_avoids_a_wall_at_the_floors_centre():
    scene = load_scene(OTHER_HOUSE)  # a wall runs through the centre of its floor
    x_m, y_m, _ = scene.robot.pose(scene.data)
    assert math.hypot(x_m - 40.0, y_m + 10.0) < 1.0
    assert not scene.robot.is_colliding(scene.data)


def test_empty_room_sources_follow_the_cubicle_only_when_declared_on_it():
    moving = load_scene(SCENES_DIR / "empty_room_cubicle.xml", cubicle_pose=(3.0, 3.0, math.pi))
    fixed = load_scene(
        SCENES_DIR / "empty_room_fixed_sources.xml", cubicle_pose=(3.0, 3.0, math.pi)
    )
    desk = _sources_by_name(moving)["event_source_desk"]
    want = np.array([3.0, 3.0, 0.0]) + _rot_z(math.pi) @ DESK_SOURCE_LOCAL_M
    np.testing.assert_allclose(desk.position_m, want, atol=1e-9)
    spot = _sources_by_name(fixed)["event_source_desk_spot"]
    assert not spot.on_cubicle
    assert spot.position_m == pytest.approx((-3.0, 3.85, 0.76))


@pytest.mark.parametrize(
    ("sites", "custom", "fragment"),
    [
        ('<site name="event_source_a"/>', "", "needs exactly one of"),
        (
            '<site name="event_source_a"/>',
            '<numeric name="event_source_a/period_s" data="5"/>'
            '<numeric name="event_source_a/rate_per_s" data="0.1"/>',
            "needs exactly one of",
        ),
        (
            '<site name="event_source_a"/>',
            '<numeric name="event_source_a/period_s" data="-5"/>',
            "must hold one positive number",
        ),
        (
            '<site name="event_source_a"/>',
            '<numeric name="event_source_a/period_s" data="2.5"/>',
            "must be a whole number of seconds",
        ),
        (
            '<site name="event_source_a"/>',
            '<numeric name="event_source_a/period_s" data="1e-9"/>',
            "must be a whole number of seconds",
        ),
        (
            '<site name="event_source_a"/>',
            '<numeric name="event_source_a/period_s" data="5"/>'
            '<numeric name="event_source_b/period_s" data="5"/>',
            "numeric 'event_source_b/period_s' names no event_source site",
        ),
        (
            '<body name="shelf" pos="1 1 0"><geom type="box" size="0.2 0.2 0.2"/>'
            '<site name="event_source_a"/></body>',
            '<numeric name="event_source_a/period_s" data="5"/>',
            "must be in the worldbody or the cubicle",
        ),
    ],
)
def test_malformed_event_source_declarations_are_rejected(tmp_path, sites, custom, fragment):
    path = _write(tmp_path, sites, f"<custom>{custom}</custom>" if custom else "")
    with pytest.raises(SceneError, match=fragment):
        load_scene(path, start_xy_m=(-3.0, -3.0))


def test_check_robot_flags_a_fallen_robot_and_one_that_left_the_floor():
    scene = load_scene(SCENES_DIR / "empty_room_cubicle.xml")
    check_robot(scene)  # standing at its start
    qpos_adr = scene.model.jnt_qposadr[scene.model.body_jntadr[scene.robot.body_id]]
    tilt_rad = math.radians(60.0)
    scene.data.qpos[qpos_adr + 3 : qpos_adr + 7] = [
        math.cos(tilt_rad / 2),
        math.sin(tilt_rad / 2),
        0,
        0,
    ]
    with pytest.raises(RobotError, match=r"robot fell over at t=0.00 s: tilted 60.0 deg"):
        check_robot(scene)
    reset_scene(scene)
    scene.data.qpos[qpos_adr + 2] = 0.5
    with pytest.raises(RobotError, match=r"robot left the floor .* \+0.500 m from the floor"):
        check_robot(scene)
    reset_scene(scene)
    scene.data.qpos[qpos_adr : qpos_adr + 2] = [9.0, 0.0]
    with pytest.raises(RobotError, match=r"at \(9.00, 0.00\), outside x in \[-7.7, 7.7\] m"):
        check_robot(scene)


def test_a_robot_driven_past_the_floors_edge_is_caught_leaving_the_floor(tmp_path):
    path = tmp_path / "small.xml"  # a 4 m x 4 m floor with nothing around it
    path.write_text(
        "<mujoco><worldbody><geom name='floor' type='plane' size='2 2 0.1'/></worldbody></mujoco>"
    )
    scene = load_scene(path, start_xy_m=(1.0, 0.0))
    scene.robot.set_wheel_speeds(scene.data, 12.0, 12.0)
    with pytest.raises(RobotError, match="robot left the floor"):
        for _ in range(round(3.0 / scene.model.opt.timestep)):
            mujoco.mj_step(scene.model, scene.data)
            check_robot(scene)


def test_loading_writes_no_mujoco_log_and_leaves_the_warning_handler_as_it_was(
    tmp_path, monkeypatch
):
    monkeypatch.chdir(tmp_path)
    handler_before = mujoco.get_mju_user_warning()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        load_scene(HOUSE_DEFAULT)
        load_scene(OTHER_HOUSE, start_xy_m=(35.0, -7.0), cubicle_pose=(40.5, -12.5, 0.0))
    assert [str(w.message) for w in caught] == []
    assert list(tmp_path.iterdir()) == []
    assert mujoco.get_mju_user_warning() is handler_before


def test_loading_the_same_scene_twice_gives_identical_models():
    first, second = load_scene(HOUSE_DEFAULT), load_scene(HOUSE_DEFAULT)
    for field in ("geom_pos", "geom_size", "body_pos", "qpos0", "actuator_ctrlrange"):
        assert np.array_equal(getattr(first.model, field), getattr(second.model, field)), field
    assert event_sources(first) == event_sources(second)
