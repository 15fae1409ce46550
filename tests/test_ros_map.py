"""ROS map_server maps as house scenes: the costmap gives the map back, the right way round."""

import numpy as np
import pytest
import yaml
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from csweep_mj.cli import main
from csweep_mj.core.evaluation import evaluate
from csweep_mj.paths import ASSETS_DIR
from csweep_mj.sim.costmap import CostmapConfig, CostmapRasterizer
from csweep_mj.sim.house_agents import make_house_agent
from csweep_mj.sim.house_env import HouseConfig, HouseWorld
from csweep_mj.sim.ros_map import merge_boxes, read_ros_map
from csweep_mj.sim.scene import load_scene

OFFICE = ASSETS_DIR / "maps" / "office.yaml"


def imported(tmp_path, *flags):
    out = tmp_path / "office.xml"
    assert main(["import-map", str(OFFICE), "--out", str(out), *flags]) == 0
    return out


def costmap_of(scene_path, resolution_m):
    scene = load_scene(scene_path)
    config = CostmapConfig(resolution_m=resolution_m)
    return CostmapRasterizer(scene.model, scene.data, config).rasterize(scene.data)


def test_the_costmap_of_an_imported_map_is_the_map_cell_for_cell(tmp_path):
    ros_map = read_ros_map(OFFICE)
    costmap = costmap_of(imported(tmp_path), ros_map.resolution_m)
    assert costmap.origin_xy_m == pytest.approx(ros_map.origin_xy_m)
    np.testing.assert_array_equal(costmap.grid == 1, ros_map.occupancy != 0)


def test_the_map_comes_out_the_right_way_round(tmp_path):
    ros_map = read_ros_map(OFFICE)
    height = ros_map.occupancy.shape[0]
    # In the image (top row = north), the cabinet fills rows 10-17, columns 70-84; in the ROS
    # convention (row 0 = south) those are rows height-18 .. height-11.
    assert (ros_map.occupancy[height - 18 : height - 10, 70:85] == 1).all()
    assert (ros_map.occupancy[10:18, 70:85] != 1).all()  # not mirrored to the south
    costmap = costmap_of(imported(tmp_path), ros_map.resolution_m)
    x_m, y_m = costmap.cell_to_world(height - 14, 77)  # the cabinet: north-east
    assert x_m > 5 and y_m > 5
    assert costmap.grid[height - 14, 77] == 1 and costmap.grid[14, 77] == 0


def test_unknown_cells_block_unless_asked_otherwise(tmp_path):
    ros_map = read_ros_map(OFFICE)
    unknown = ros_map.occupancy == -1
    assert unknown.any()
    blocked = costmap_of(imported(tmp_path), 0.1).grid == 1
    (tmp_path / "free").mkdir()
    open_ = costmap_of(imported(tmp_path / "free", "--unknown-free"), 0.1).grid == 1
    assert blocked[unknown].all() and not open_[unknown].any()


@settings(max_examples=60, deadline=None)
@given(arrays(bool, st.tuples(st.integers(1, 12), st.integers(1, 12))))
def test_merged_boxes_tile_the_blocked_cells_exactly(blocked):
    cover = np.zeros(blocked.shape, dtype=int)
    for r0, c0, r1, c1 in merge_boxes(blocked):
        assert r0 < r1 and c0 < c1
        cover[r0:r1, c0:c1] += 1
    np.testing.assert_array_equal(cover, blocked.astype(int))  # every cell once, no other


def test_a_wall_is_one_box_not_one_per_cell():
    blocked = np.zeros((40, 40), dtype=bool)
    blocked[5, 3:30] = True  # a horizontal wall
    blocked[10:35, 20] = True  # a vertical one
    assert len(merge_boxes(blocked)) == 2


def test_the_robot_drives_an_imported_building_with_a_cubicle(tmp_path):
    scene = load_scene(imported(tmp_path, "--cubicle=1.5,1.5,90"))
    assert scene.cubicle_body_id is not None
    world = HouseWorld(scene, HouseConfig(costmap=CostmapConfig(resolution_m=0.1)))
    agent = make_house_agent("adt-greedy", world, seed=0)
    measure = evaluate(world, agent, seed=0, steps_s=120)
    assert measure.decisions > 0 and world.metrics.n_occurred > 0


def test_a_scale_mode_map_is_refused_in_one_line_and_the_message_counts_the_written_geoms(
    tmp_path, capsys
):
    import shutil

    from csweep_mj.sim.ros_map import RosMapError

    image = OFFICE.parent / str(yaml.safe_load(OFFICE.read_text())["image"])
    shutil.copy(image, tmp_path / image.name)
    scale = tmp_path / "scale.yaml"
    scale.write_text(OFFICE.read_text().replace("mode: trinary", "") + "mode: scale\n")
    with pytest.raises(RosMapError, match="mode scale is not supported"):
        read_ros_map(scale)
    out = imported(tmp_path)
    printed = capsys.readouterr().out
    geoms = int(printed.split(" geoms")[0].rsplit(" ", 1)[1])
    assert geoms == out.read_text().count("<geom ") and geoms < load_scene(out).model.ngeom


@pytest.mark.parametrize("scene", ["house_default", "empty_room_cubicle"])
def test_a_scenes_costmap_saved_as_a_ros_map_comes_back_cell_for_cell(scene, tmp_path):
    out = tmp_path / f"{scene}.yaml"
    assert main(["costmap", "--scene", scene, "--ros-map", str(out),
                 "--out", str(tmp_path / "c.npy")]) == 0
    original = np.load(tmp_path / "c.npy")
    saved = yaml.safe_load(out.read_text())
    assert saved["image"] == f"{scene}.pgm" and saved["mode"] == "trinary"
    pixels = cv2_read(tmp_path / f"{scene}.pgm")
    assert set(np.unique(pixels)) <= {0, 254}
    np.testing.assert_array_equal(np.flipud(pixels) == 0, original == 1)  # top row: max y
    ros = read_ros_map(out)
    np.testing.assert_array_equal(ros.occupancy, original.astype(np.int8))
    imported = tmp_path / "imported.xml"  # and on through import-map to a scene again
    assert main(["import-map", str(out), "--out", str(imported)]) == 0
    assert main(["costmap", "--scene", str(imported), "--out", str(tmp_path / "again.npy"),
                 "--resolution-m", str(saved["resolution"])]) == 0
    np.testing.assert_array_equal(np.load(tmp_path / "again.npy"), original)


def cv2_read(path):
    import cv2

    return cv2.imread(str(path), cv2.IMREAD_UNCHANGED)


def test_costmap_needs_an_output_and_refuses_a_ros_map_that_exists(tmp_path, capsys):
    assert main(["costmap", "--scene", "empty_room_cubicle"]) == 2
    (tmp_path / "m.pgm").write_bytes(b"someone's map")
    assert main(["costmap", "--scene", "empty_room_cubicle", "--ros-map",
                 str(tmp_path / "m.yaml")]) == 2
    err = capsys.readouterr().err
    assert "--out COSTMAP.npy, --ros-map" in err and "m.pgm exists" in err
    assert (tmp_path / "m.pgm").read_bytes() == b"someone's map"
