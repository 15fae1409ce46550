"""The fast model of the house (``csweep_mj.sim.house_model``): drives, draws, branching."""

import json
import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csweep_mj.experiments.furniture import FurnitureGrid
from csweep_mj.sim.costmap import CostmapConfig
from csweep_mj.sim.house_agents import PolicyHouse
from csweep_mj.sim.house_env import HouseConfig, HouseError, HouseWorld
from csweep_mj.sim.house_model import (
    CubicleDraws,
    DriveTime,
    HouseModelSpec,
    HouseModelWorld,
    ModelConfig,
    PathGeometry,
)
from csweep_mj.sim.scene import cubicle_pose, event_sources, load_scene

DATA_DIR = Path(__file__).parent / "data"
ROOM = DATA_DIR / "tiny_cubicle_room.xml"
CALIBRATION = Path(__file__).parents[1] / "eval" / "house_model" / "calibration.json"
COARSE = HouseConfig(costmap=CostmapConfig(resolution_m=0.4))


def model_world(config: HouseConfig = COARSE, **draws) -> HouseModelWorld:
    return HouseModelWorld(load_scene(ROOM), config, 0, ModelConfig(cubicle=CubicleDraws(**draws)))


def random_run(world, seed: int, decisions: int) -> list:
    """(obs, reward, info) of ``decisions`` uniformly drawn goals from a reset with ``seed``."""
    rng = np.random.default_rng(seed)
    obs, info = world.reset(seed=seed)
    out = [(obs, 0.0, info)]
    for _ in range(decisions):
        valid = np.flatnonzero(info["action_mask"])
        obs, reward, _, _, info = world.step(int(valid[rng.integers(valid.size)]))
        out.append((obs, reward, info))
    return out


def test_the_shipped_drive_time_fit_is_the_calibrations() -> None:
    fit = json.loads(CALIBRATION.read_text())["fit"]
    assert DriveTime() == DriveTime(**fit)


def test_a_drive_takes_the_fitted_time_for_its_path_and_ends_at_its_goal() -> None:
    world = model_world(randomize=False)
    world.reset(seed=3)
    goal = int(np.flatnonzero(world.goal_mask())[-1])
    path = PathGeometry.of(world.planned_path(goal), world.robot_xy_yaw()[2])
    _, _, _, _, info = world.step(goal)
    expected = DriveTime().duration_s(path.length_m, path.turn_rad)
    assert info["status"] == "arrived"
    assert info["duration_s"] == pytest.approx(math.ceil(expected * 10 - 1e-9) / 10)
    assert world.robot_cell == goal
    assert info["distance_m"] == pytest.approx(path.length_m)
    # One sighting a second, each where the robot was then.
    assert len(info["sight_cells"]) == math.floor(info["time_s"])


def test_path_geometry_counts_the_first_turn_and_every_corner() -> None:
    square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 1.0], [0.0, 1.0]])
    path = PathGeometry.of(square, yaw_rad=math.pi / 2)
    assert path.length_m == pytest.approx(3.0)
    assert path.turn_rad == pytest.approx(3 * math.pi / 2)  # the first heading, then two corners
    assert len(path.lengths_m) == 3  # the zero-length segment is dropped


def test_the_same_seed_gives_the_same_run_bit_for_bit() -> None:
    first = random_run(model_world(), seed=5, decisions=15)
    second = random_run(model_world(), seed=5, decisions=15)
    for (o1, r1, i1), (o2, r2, i2) in zip(first, second, strict=True):
        assert np.array_equal(o1, o2) and r1 == r2 and i1["time_s"] == i2["time_s"]


def test_each_reset_draws_a_new_cubicle_pose_and_the_desk_source_moves_with_it() -> None:
    world = model_world()
    poses, desks = set(), set()
    for seed in range(6):
        world.reset(seed=seed)
        poses.add(tuple(round(v, 6) for v in cubicle_pose(world.scene)))
        desk = next(s for s in event_sources(world.scene) if s.on_cubicle)
        desks.add(tuple(round(v, 6) for v in desk.position_m[:2]))
        assert world.robot_cell in set(world.free_cells.tolist())
    assert len(poses) == 6 and len(desks) == 6


@settings(max_examples=15, deadline=None)
@given(seed=st.integers(0, 10_000))
def test_a_drawn_pose_keeps_the_rules(seed: int) -> None:
    excluded = (0.0, 0.0, 0.0)
    world = model_world(exclude_poses=(excluded,), exclude_radius_m=1.5, exclude_yaw_deg=90.0)
    world.reset(seed=seed)
    pose = cubicle_pose(world.scene)
    draws = world.model_config.cubicle
    assert not draws.excludes(pose)
    region = world.scene.cubicle_region_m
    assert region.x_min_m + 1.2 <= pose.x_m <= region.x_max_m - 1.2
    assert region.y_min_m + 1.2 <= pose.y_m <= region.y_max_m - 1.2
    # Every source can be seen from a reachable cell.
    reachable = world.goal_mask().reshape(world.grid_shape)
    assert reachable.sum() > 0
    rates = world.event_rate_map().reshape(world.grid_shape)
    for source in world.source_positions_m:
        assert np.any(reachable & (rates > 0))
        assert np.isfinite(source).all()


def test_a_region_without_room_for_the_cubicle_is_refused() -> None:
    world = model_world(exclude_poses=((0.0, 0.0, 0.0),), exclude_radius_m=20.0,
                        exclude_yaw_deg=180.0, max_tries=20)
    with pytest.raises(HouseError, match="no cubicle pose fits"):
        world.reset(seed=0)


def test_a_snapshot_restores_the_run_bit_for_bit() -> None:
    world = model_world(COARSE.__class__(
        wheel_speed_noise=0.1, stop_midway_prob=0.3, costmap=COARSE.costmap
    ))
    run = random_run(world, seed=2, decisions=8)
    info = run[-1][2]
    state = world.snapshot()
    goals = np.flatnonzero(info["action_mask"])[[3, 40, 90]]
    first = [world.step(int(g)) for g in goals]
    world.restore(state)
    world.step(int(goals[-1]))  # a branch ...
    world.restore(state)  # ... put back
    again = [world.step(int(g)) for g in goals]
    for a, b in zip(first, again, strict=True):
        assert np.array_equal(a[0], b[0]) and a[1] == b[1]
        assert a[4]["time_s"] == b[4]["time_s"] and a[4]["detections"] == b[4]["detections"]


def test_with_the_layout_fixed_the_model_starts_where_physics_does() -> None:
    model = model_world(randomize=False)
    physics = HouseWorld(load_scene(ROOM), COARSE)
    _, info_m = model.reset(seed=11)
    _, info_p = physics.reset(seed=11)
    assert info_m["robot_cell"] == info_p["robot_cell"]
    assert np.array_equal(info_m["action_mask"], info_p["action_mask"])


@pytest.mark.parametrize("kind", ["physics", "model"])
def test_without_the_wait_action_the_own_cell_is_no_goal_and_every_decision_drives(kind) -> None:
    def make(config: HouseConfig) -> HouseWorld:
        return HouseWorld(load_scene(ROOM), config) if kind == "physics" else model_world(config)

    world = make(replace(COARSE, wait_action=False))
    _, info = world.reset(seed=0)
    rng = np.random.default_rng(0)
    for _ in range(8):
        assert not info["action_mask"][world.robot_cell]
        assert info["action_mask"].sum() == world.goal_mask().sum() > 0
        valid = np.flatnonzero(info["action_mask"])
        _, _, _, _, info = world.step(int(valid[rng.integers(valid.size)]))
        assert info["status"] != "waited"
    # With it (the default) the own cell is a goal: a one-second wait.
    world = make(COARSE)
    world.reset(seed=0)
    _, _, _, _, info = world.step(world.robot_cell)
    assert info["status"] == "waited" and info["duration_s"] == 1.0


def test_the_furniture_baselines_keep_the_papers_action_set() -> None:
    grid = FurnitureGrid(
        str(ROOM), ((1.0, 1.0, 0.0),), ("dps-max", "adt-greedy"), (0,), 60, "out",
        policy="p.pt", house=replace(COARSE, wait_action=False),
    )
    houses = {run.agent: run.house for run in grid.runs()}
    assert not houses["dps-max"].wait_action and houses["adt-greedy"].wait_action


def test_the_rate_map_is_each_sources_share_within_the_detection_radius() -> None:
    world = model_world(randomize=False)
    world.reset(seed=0)
    rates = world.event_rate_map()
    xy = np.stack(np.meshgrid(np.arange(world.grid_shape[1]), np.arange(world.grid_shape[0])))
    res, (ox, oy) = world.resolution_m, world.costmap.origin_xy_m
    x_m, y_m = (ox + (xy[0] + 0.5) * res).ravel(), (oy + (xy[1] + 0.5) * res).ravel()
    expected = np.zeros_like(rates)
    total = world.dps_upper_bound
    for (sx, sy), loc in zip(world.source_positions_m, world.locations, strict=True):
        expected += (np.hypot(x_m - sx, y_m - sy) <= 2.0) * loc.rate_per_s / total
    np.testing.assert_allclose(rates, expected, rtol=1e-6)


def test_the_spec_holds_its_evaluation_poses_out_of_the_draws() -> None:
    pose = (1.0, 1.0, 0.5)
    spec = HouseModelSpec(scene=str(ROOM), house=COARSE, eval_poses=(pose,))
    assert spec.training_model().cubicle.excludes(pose)
    (evaluation,) = spec.make_eval_worlds()
    evaluation.reset(seed=4)
    assert np.allclose(cubicle_pose(evaluation.scene), pose)
    assert not evaluation.draws_own_start and spec.make().draws_own_start


def test_a_scene_without_a_cubicle_cannot_randomise_one() -> None:
    with pytest.raises(HouseError, match="no cubicle"):
        HouseModelWorld(load_scene(DATA_DIR / "tiny_room.xml"), replace(COARSE))


# -- training in the model --------------------------------------------------------------------


def _model_config(**overrides):
    import dataclasses

    from csweep_mj.agents.trainer import RLearningConfig

    house = replace(COARSE, wait_action=False)
    spec = HouseModelSpec(scene=str(ROOM), house=house, eval_poses=((1.0, 1.0, 0.0),))
    settings_ = dict(
        world=spec,
        network="unet-aux",
        aux_weight=1.0,
        branches=2,
        reward="smdp-rate",
        rho_step=1e-2,
        buffer_size=2_000,
        learning_starts=60,
        batch_size=8,
        eval_interval_steps=50,
        eval_duration_s=60.0,
        max_steps=100,
        patience=10,
        learning_rate=1e-3,
        target_sync_steps=20,
        replay_dtype="float16",
        threads=1,
    )
    settings_.update(overrides)
    return dataclasses.replace(RLearningConfig(), **settings_)


def test_the_trainer_trains_in_the_model_with_branches_and_the_auxiliary_head(tmp_path) -> None:
    import torch
    from kill_after import KillAfter

    from csweep_mj.agents.checkpoint import load_policy
    from csweep_mj.agents.trainer import train
    from csweep_mj.agents.unet import UNetQNet

    config = _model_config()
    whole = train(config, tmp_path / "whole.pt")
    assert whole.steps == 100 and len(whole.evaluations) == 2
    policy = load_policy(whole.policy_path)
    assert isinstance(policy.network(), UNetQNet)
    details = policy.metadata.world_details
    assert details["eval_poses"] == [[1.0, 1.0, 0.0]]
    assert details["model"]["cubicle"]["exclude_poses"] == [[1.0, 1.0, 0.0]]
    # The house it runs in keeps the cell and the action set it was trained with.
    assert PolicyHouse.of(whole.policy_path) == PolicyHouse(0.4, False, False)
    # The furniture table calls a held-out pose unseen, and one the draws allowed seen.
    grid = FurnitureGrid(
        config.world.scene, ((1.0, 1.0, 0.0),), ("dps-max",), (0,), 60, str(tmp_path / "f"),
        policy=str(whole.policy_path),
    )
    seen = grid.seen_in_training()
    assert not seen((1.0, 1.0, 0.0)) and not seen((1.5, 1.0, math.radians(10)))
    assert seen((1.0, 1.0, math.radians(90))) and seen((-2.0, 1.0, 0.0))
    # Killed after its first evaluation, the same command ends where the unbroken run did.
    with pytest.raises(KeyboardInterrupt):
        train(config, tmp_path / "broken.pt", progress=KillAfter(1))
    resumed = train(config, tmp_path / "broken.pt")
    assert resumed.resumed_from_step == 50 and resumed.evaluations == whole.evaluations
    assert torch.equal(
        load_policy(tmp_path / "broken.pt").params, load_policy(whole.policy_path).params
    )


def test_branching_needs_a_world_that_can_branch_and_the_auxiliary_loss_its_head(tmp_path):
    from csweep_mj.agents.errors import RLearningError
    from csweep_mj.agents.trainer import RLearningConfig, train

    with pytest.raises(RLearningError, match="cannot branch"):
        train(RLearningConfig(branches=2), tmp_path / "grid.pt")
    with pytest.raises(RLearningError, match="unet-aux"):
        _model_config(network="unet")


def test_branches_near_the_sources_drive_to_cells_where_events_are_seen() -> None:
    from csweep_mj.agents.trainer import _Instance

    stored: list[int] = []
    for share, expected_near in ((1.0, 4), (0.5, 2)):
        inst = _Instance(_model_config(branches=4, branch_near_sources=share), Path("p.pt"))
        inst.begin_segment()
        rates = inst.world.event_rate_map()
        stored.clear()
        inst.store = lambda add, action, *rest: stored.append(action)  # type: ignore[method-assign]
        inst.branch(4)
        assert len(stored) == 4
        assert sum(rates[a] > 0 for a in stored[-expected_near:]) == expected_near
    with pytest.raises(Exception, match="needs branches"):
        _model_config(branches=0, branch_near_sources=0.5)
