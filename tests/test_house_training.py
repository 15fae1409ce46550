"""Route data in the house, its SMDP transitions, and DPS-max trained off-policy from them."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
import torch
from kill_after import KillAfter

from csweep_mj.agents.checkpoint import CheckpointMismatchError, check_fits, load_policy
from csweep_mj.agents.trainer import RLearningConfig
from csweep_mj.core.world import OBSTACLE_CHANNEL, UNCERTAINTY_CHANNEL, telescoping_reward
from csweep_mj.paths import SCENES_DIR
from csweep_mj.sim.costmap import CostmapConfig
from csweep_mj.sim.house_data import (
    HouseDataError,
    collect,
    load_transitions,
    read_data,
)
from csweep_mj.sim.house_env import FURNITURE_CHANNEL, HouseConfig, HouseWorld
from csweep_mj.sim.house_training import HouseWorldSpec, replay_from_data, train_house
from csweep_mj.sim.routes import RouteError, load_route
from csweep_mj.sim.scene import load_scene

DATA_DIR = Path(__file__).parent / "data"
TINY_ROOM = DATA_DIR / "tiny_room.xml"
TINY_ROUTE = DATA_DIR / "tiny_room_route.json"
ROUTES_DIR = SCENES_DIR.parent / "routes"


@pytest.fixture(scope="module")
def tiny_data(tmp_path_factory: pytest.TempPathFactory) -> Path:
    out = tmp_path_factory.mktemp("data") / "tiny.npz"
    summary = collect(
        load_scene(TINY_ROOM),
        load_route(TINY_ROUTE),
        [],
        duration_s=900,
        seed=0,
        out=out,
        move_every_s=300,
    )
    assert summary.segments == 3 and summary.detections > 0
    return out


def _short_training() -> RLearningConfig:
    """50 updates in the tiny room and one short evaluation: training's plumbing, not learning."""
    return RLearningConfig(
        world=HouseWorldSpec(scene=str(TINY_ROOM)), max_steps=50, eval_interval_steps=50,
        eval_duration_s=20, learning_starts=32, threads=1,
    )


def test_shipped_routes_load_and_lie_on_their_floors() -> None:
    for path, scene in (
        ("empty_room_lawnmower.json", "empty_room_cubicle.xml"),
        ("house_open_room_lawnmower.json", "house_default.xml"),
        ("house_open_room_stops.json", "house_default.xml"),
    ):
        route = load_route(ROUTES_DIR / path)
        extent = load_scene(SCENES_DIR / scene).floor_extent_m
        assert all(extent.contains(x, y) for x, y in route.waypoints_m.tolist())


def test_a_route_file_of_another_format_is_refused(tmp_path: Path) -> None:
    bad = tmp_path / "bad.json"
    bad.write_text('{"format": "something", "version": 1, "waypoints_m": [[0, 0], [1, 1]]}')
    with pytest.raises(RouteError, match="not a route file"):
        load_route(bad)
    bad.write_text('{"format": "csweep_mj.route", "version": 1, "waypoints_m": [[0, 0]]}')
    with pytest.raises(RouteError, match="at least two"):
        load_route(bad)
    for pause in ("-1", "1.5", "true", '"6"'):
        bad.write_text('{"format": "csweep_mj.route", "version": 1, '
                       f'"waypoints_m": [[0, 0], [1, 1]], "pause_s": {pause}}}')
        with pytest.raises(RouteError, match="pause_s"):
            load_route(bad)
    head = '{"format": "csweep_mj.route", '
    for body, fragment in (
        ('"version": true, "waypoints_m": [[0, 0], [1, 1]]}', "route version True"),
        ('"version": 1, "waypoints_m": [[0, 0], [1, 1]], "pauses": 3}', "unknown keys"),
        ('"version": 1, "version": 1, "waypoints_m": [[0, 0], [1, 1]]}', "repeats the keys"),
        ('"version": 1, "waypoints_m": [[0, 0], [1, 1]], "description": 7}', "must be text"),
    ):
        bad.write_text(head + body)
        with pytest.raises(RouteError, match=fragment):
            load_route(bad)


def test_a_route_with_pauses_stops_after_each_drive_with_one_second_waits(tmp_path: Path) -> None:
    """Every drive of the data is followed by ``pause_s`` decisions that choose the robot's own
    cell and last one second each (unless a pause is cut short in a wall's margin)."""
    paused = tmp_path / "paused.json"
    text = TINY_ROUTE.read_text()
    paused.write_text(text.replace('"waypoints_m"', '"pause_s": 3, "waypoints_m"'))
    out = tmp_path / "paused.npz"
    collect(load_scene(TINY_ROOM), load_route(paused), [], duration_s=200, seed=0, out=out)
    a = read_data(out).arrays
    actions, robot = a["decision_action"], a["decision_robot_cell"]
    t_s = a["decision_t_s"]
    waits = np.flatnonzero(actions[1:] == robot[:-1]) + 1  # the goal was the cell it stood on
    drives = np.flatnonzero((actions[1:] >= 0) & (actions[1:] != robot[:-1])) + 1
    assert waits.size >= 2 * drives.size  # most pauses run their full three seconds
    inside = waits[waits < actions.size - 1]  # the time limit may cut the run's last decision
    np.testing.assert_allclose(t_s[inside] - t_s[inside - 1], 1.0)
    assert np.all(robot[waits] == robot[waits - 1])  # a wait does not move the robot's cell
    is_wait = np.zeros(actions.size, dtype=np.int8)
    is_wait[waits] = 1
    edges = np.flatnonzero(np.diff(np.r_[0, is_wait, 0]))  # where each run of waits starts, ends
    assert (edges[1::2] - edges[::2]).max() == 3  # no pause is longer than the route's


def test_collection_is_deterministic_for_a_seed(tiny_data: Path, tmp_path: Path) -> None:
    again = tmp_path / "again.npz"
    collect(load_scene(TINY_ROOM), load_route(TINY_ROUTE), [], duration_s=900, seed=0, out=again,
            move_every_s=300)
    first, second = read_data(tiny_data).arrays, read_data(again).arrays
    for name in first:
        if name != "meta":
            floats = first[name].dtype.kind == "f"
            assert np.array_equal(first[name], second[name], equal_nan=floats), name


@pytest.mark.parametrize("furniture", [False, True], ids=["paper-state", "furniture-channel"])
def test_states_rebuilt_from_sightings_equal_the_worlds_observations(
    tmp_path: Path, furniture: bool
) -> None:
    """Drive the route by hand, keep every observation, and compare with the data's states
    (with ``furniture_channel``, in the empty room with its cubicle moved)."""
    if furniture:
        scene_path = SCENES_DIR / "empty_room_cubicle.xml"
        route_path = ROUTES_DIR / "empty_room_lawnmower.json"
        poses = [(-3.0, 3.0, 0.0)]
        house = HouseConfig(furniture_channel=True, costmap=CostmapConfig(resolution_m=0.5))
    else:
        scene_path, route_path, poses, house = TINY_ROOM, TINY_ROUTE, [], HouseConfig()
    out = tmp_path / "one.npz"
    collect(load_scene(scene_path), load_route(route_path), poses, duration_s=200, seed=3,
            out=out, config=house)
    data = read_data(out)
    transitions = load_transitions(data)
    assert transitions.channels == (4 if furniture else 3)
    # Rebuild the same run independently: the same route in a fresh world, same seed.
    world = HouseWorld(load_scene(scene_path), house, event_instance=3)
    from csweep_mj.sim.house_data import _start_segment

    for pose in poses:
        world.move_cubicle(pose)
    agent, obs, info = _start_segment(world, load_route(route_path), 3, 0, 200)
    observations = [obs]
    truncated = False
    while not truncated:
        obs, _, _, truncated, info = world.step(agent.act(obs, info))
        observations.append(obs)
    assert len(observations) == len(transitions.state_robot)
    for k, expected in enumerate(observations):
        rebuilt = transitions.observation(k).reshape(expected.shape)
        np.testing.assert_array_equal(rebuilt[:2], expected[:2])
        np.testing.assert_array_equal(rebuilt[3:], expected[3:])
        # float16 storage rounds the uncertainty channel to 2^-11 relative
        np.testing.assert_allclose(
            rebuilt[UNCERTAINTY_CHANNEL], expected[UNCERTAINTY_CHANNEL], rtol=2**-10, atol=1e-6
        )


def test_the_furniture_channel_marks_the_cubicles_cells_wherever_it_stands() -> None:
    room = str(SCENES_DIR / "empty_room_cubicle.xml")
    house = HouseConfig(furniture_channel=True, costmap=CostmapConfig(resolution_m=0.25))
    plain, _ = HouseWorldSpec(room, house=replace(house, furniture_channel=False)).make().reset()
    assert plain.shape[0] == 3  # the paper's state unless asked
    grids = []
    for pose in ((-3.0, 3.0, 0.0), (3.0, -3.0, math.pi / 2)):
        world = HouseWorldSpec(room, cubicle=pose, house=house).make()
        obs, _ = world.reset(seed=0)
        costmap, cubicle = obs[OBSTACLE_CHANNEL], obs[FURNITURE_CHANNEL]
        assert cubicle.sum() > 0 and np.all(costmap >= cubicle)  # blocked cells only
        rows, cols = np.nonzero(cubicle)  # their bounding box is centred on the cubicle's pose
        centre = world.costmap.cell_to_world((rows.min() + rows.max()) // 2,
                                             (cols.min() + cols.max()) // 2)
        assert math.dist(centre, pose[:2]) < 0.4
        grids.append((costmap, cubicle))
    (costmap_a, cubicle_a), (costmap_b, cubicle_b) = grids
    assert not np.array_equal(cubicle_a, cubicle_b)
    # the costmap less the cubicle's cells is the empty room, the same at both poses
    np.testing.assert_array_equal(costmap_a - cubicle_a, costmap_b - cubicle_b)


def test_a_policy_with_the_furniture_channel_runs_with_it_and_not_without(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    from csweep_mj.cli import main

    room = SCENES_DIR / "empty_room_cubicle.xml"
    house = HouseConfig(furniture_channel=True, costmap=CostmapConfig(resolution_m=0.5))
    data_path = tmp_path / "f.npz"
    collect(load_scene(room), load_route(ROUTES_DIR / "empty_room_lawnmower.json"),
            [(-3.0, 3.0, 0.0)], duration_s=120, seed=0, out=data_path, config=house)
    spec = HouseWorldSpec(scene=str(room), house=house)
    config = replace(_short_training(), world=spec)
    policy = tmp_path / "f.pt"
    train_house(read_data(data_path), config, policy)
    with pytest.raises(CheckpointMismatchError, match="3 observation channels, trained with 4"):
        check_fits(load_policy(policy).metadata, replace(spec, house=replace(
            house, furniture_channel=False)).make())
    # the command line turns the channel on for such a policy without being told
    assert main(["house", "eval", "--scene", str(room), "--agent", "dps-max", "--policy",
                 str(policy), "--cubicle=3,-3,90", "--duration-s", "20", "--json"]) == 0
    assert '"dps"' in capsys.readouterr().out


def test_transitions_carry_the_telescoping_reward_and_the_steps_outcomes(tiny_data: Path) -> None:
    data = read_data(tiny_data)
    t = load_transitions(data)
    a = data.arrays
    real = np.flatnonzero(~t.relabelled)
    assert real.size == np.count_nonzero(a["decision_action"] >= 0)
    rows = np.flatnonzero(a["decision_action"] >= 0)
    for k, row in zip(real.tolist(), rows.tolist(), strict=True):
        n = int(a["decision_n"][row])
        phi, prev_phi = a["decision_detections_total"][row], a["decision_detections_total"][row - 1]
        t_n, t_prev = a["decision_t_s"][row], a["decision_t_s"][row - 1]
        expected = telescoping_reward(n, phi, t_n, prev_phi, t_prev if n > 1 else 1.0)
        assert t.reward[k] == pytest.approx(expected, abs=1e-6)
        assert t.detections[k] == phi - prev_phi
        assert t.duration_s[k] == pytest.approx(t_n - t_prev, abs=1e-4)
        assert t.action[k] == a["decision_action"][row]


def test_relabelling_adds_transitions_to_cells_the_drives_passed(tiny_data: Path) -> None:
    data = read_data(tiny_data)
    plain = load_transitions(data)
    relabelled = load_transitions(data, relabel_every_s=2.0)
    extra = np.flatnonzero(relabelled.relabelled)
    assert extra.size > 2 * plain.action.size
    # a relabelled action is where the robot was when its next state was taken
    landed = relabelled.state_robot[relabelled.next_id[extra]]
    assert np.array_equal(relabelled.action[extra], landed)
    assert np.all(relabelled.duration_s[extra] > 0)
    # a relabelled transition is shorter than the real one from the same state
    real_duration = {int(s): float(d) for s, d, r in zip(
        relabelled.obs_id, relabelled.duration_s, relabelled.relabelled, strict=True) if not r}
    assert all(relabelled.duration_s[k] < real_duration[int(relabelled.obs_id[k])] for k in extra)


def test_horizon_relabelling_adds_each_later_cell_once_with_the_outcome_of_the_route_there(
    tiny_data: Path,
) -> None:
    data = read_data(tiny_data)
    plain = load_transitions(data, relabel_every_s=2.0)
    horizon_s = 30.0
    t = load_transitions(data, relabel_every_s=2.0, relabel_horizon_s=horizon_s)
    key = list(zip(t.obs_id.tolist(), t.next_id.tolist(), t.action.tolist(), strict=True))
    plain_key = list(zip(plain.obs_id.tolist(), plain.next_id.tolist(), plain.action.tolist(),
                         strict=True))
    assert np.array_equal(t.state_robot, plain.state_robot)  # no new states, only new edges
    plain_edges = set(plain_key)
    extra = [k for k, edge in enumerate(key) if edge not in plain_edges]
    assert len(key) == len(plain_key) + len(extra) and len(extra) > plain.action.size
    # one transition per (state, cell), never to the state's own cell, within the horizon
    assert len(set((s, a) for s, _, a in key)) == len(key)
    assert np.all(t.action[extra] != t.state_robot[t.obs_id[extra]])
    assert np.all(t.duration_s[extra] <= horizon_s + 1e-3)
    assert np.array_equal(t.action[extra], t.state_robot[t.next_id[extra]])
    # independently: each hindsight transition is the route's own decisions chained, the last
    # one possibly cut short at a relabelled sighting, and sums their detections and seconds
    real = {int(s): k for k, s in enumerate(plain.obs_id) if not plain.relabelled[k]}
    cut = {(int(s), int(n)): k for k, (s, n) in enumerate(zip(plain.obs_id, plain.next_id,
                                                              strict=True)) if plain.relabelled[k]}
    for k in extra:
        state, target = int(t.obs_id[k]), int(t.next_id[k])
        seconds, detections = 0.0, 0.0
        while (state, target) not in cut and state != target:
            step = real[state]
            seconds += plain.duration_s[step]
            detections += plain.detections[step]
            state = int(plain.next_id[step])
        if state != target:
            seconds += plain.duration_s[cut[(state, target)]]
            detections += plain.detections[cut[(state, target)]]
        assert t.detections[k] == detections
        assert t.duration_s[k] == pytest.approx(seconds, abs=1e-2)
    with pytest.raises(HouseDataError, match="horizon must be >= 0"):
        load_transitions(data, relabel_horizon_s=-1.0)


def test_a_damaged_data_file_is_refused(tiny_data: Path, tmp_path: Path) -> None:
    cut = tmp_path / "cut.npz"
    cut.write_bytes(tiny_data.read_bytes()[:1000])
    with pytest.raises(HouseDataError, match="cannot be read"):
        read_data(cut)
    with pytest.raises(HouseDataError, match="does not exist"):
        read_data(tmp_path / "missing.npz")


def _set_entry(name: str, index: int, value: float):
    def edit(arrays: dict) -> None:
        arrays[name] = arrays[name].copy()
        arrays[name][index] = value

    return edit


@pytest.mark.parametrize(
    "edit, fragment",
    [
        (_set_entry("decision_t_s", 3, 1.0), "decision times that go backwards"),
        (_set_entry("decision_t_s", 2, np.nan), "decision time that is negative, NaN"),
        (_set_entry("sight_t_s", 5, -1.0), "sight time that is negative"),
        (_set_entry("decision_detections_total", 4, -2), "detection counts that are negative"),
        (_set_entry("detection_t_s", 0, np.inf), "detection time that is negative, NaN or inf"),
        (_set_entry("sight_segment", 0, 2), "sights out of segment order"),
    ],
)
def test_data_whose_timelines_break_is_refused_on_loading(
    tiny_data: Path, tmp_path: Path, edit, fragment
) -> None:
    with np.load(tiny_data, allow_pickle=False) as npz:
        arrays = {k: npz[k] for k in npz.files}
    edit(arrays)
    broken = tmp_path / "broken.npz"
    np.savez(broken, **arrays)
    with pytest.raises(HouseDataError, match=fragment):
        read_data(broken)
    assert read_data(tiny_data).meta  # the original loads


def test_off_policy_training_from_a_route_ranks_the_sources_cells_above_far_ones(
    tiny_data: Path, tmp_path: Path
) -> None:
    data = read_data(tiny_data)
    spec = HouseWorldSpec(scene=str(TINY_ROOM))
    config = RLearningConfig(
        world=spec,
        learning_rate=1e-3,
        max_steps=750,
        eval_interval_steps=750,
        eval_duration_s=100,
        decisions_per_reset=50,
        learning_starts=32,
        target_sync_steps=100,
        seed=0,
        threads=1,
    )
    out = tmp_path / "tiny.pt"
    result = train_house(data, config, out, relabel_every_s=2.0)
    assert result.steps == 750 and out.exists()
    policy = load_policy(out)
    world = spec.make()
    check_fits(policy.metadata, world)
    net = policy.network()
    obs, info = world.reset(seed=0, options={"start_xy_m": (-2.0, -2.0)})
    with torch.no_grad():
        q = net(torch.from_numpy(obs)[None, None])[0, 0].numpy()
    free = info["action_mask"]
    near = np.array([world.cell_of(2.0, 2.0), world.cell_of(1.8, 2.2), world.cell_of(2.2, 1.8)])
    far = np.array([world.cell_of(-2.0, 2.0), world.cell_of(2.0, -2.0), world.cell_of(0.0, -2.2)])
    assert free[near].all() and free[far].all()
    assert q[near].min() > q[far].max()


def test_a_policy_from_another_scene_is_refused_and_a_moved_cubicle_is_not(
    tiny_data: Path, tmp_path: Path
) -> None:
    data = read_data(tiny_data)
    config = _short_training()
    out = tmp_path / "p.pt"
    train_house(data, config, out)
    metadata = load_policy(out).metadata
    other = HouseWorldSpec(scene=str(SCENES_DIR / "empty_room_cubicle.xml")).make()
    with pytest.raises(CheckpointMismatchError, match="grid"):
        check_fits(metadata, other)
    coarse = replace(HouseWorldSpec(scene=str(TINY_ROOM)).house.costmap, resolution_m=0.2)
    coarse_world = HouseWorldSpec(
        scene=str(TINY_ROOM), house=replace(HouseWorldSpec().house, costmap=coarse)
    ).make()
    with pytest.raises(CheckpointMismatchError):
        check_fits(metadata, coarse_world)
    # the empty room's cubicle moved: a policy of that room fits it
    room = HouseWorldSpec(scene=str(SCENES_DIR / "empty_room_cubicle.xml"))
    moved = HouseWorldSpec(scene=room.scene, cubicle=(3.0, -3.0, math.pi / 2)).make()
    from csweep_mj.agents.checkpoint import world_identity

    assert world_identity(moved) == world_identity(room.make())


def test_data_keeps_its_house_settings_and_training_builds_its_worlds_with_them(
    tmp_path: Path,
) -> None:
    house = HouseConfig(
        costmap=CostmapConfig(resolution_m=0.2), wheel_speed_noise=0.1, stop_midway_prob=0.2
    )
    out = tmp_path / "noisy.npz"
    summary = collect(load_scene(TINY_ROOM), load_route(TINY_ROUTE), [], duration_s=120, seed=1,
                      out=out, config=house)
    data = read_data(out)
    assert data.house_config == house
    assert data.grid_shape == (30, 30)
    assert summary.failures > 0  # drives stopped midway, as the settings asked
    spec = HouseWorldSpec(scene=str(TINY_ROOM), house=data.house_config)
    config = replace(_short_training(), world=spec)
    train_house(data, config, tmp_path / "noisy.pt")
    check_fits(load_policy(tmp_path / "noisy.pt").metadata, spec.make())


def test_every_cubicle_pose_is_checked_before_the_drive_starts(tmp_path: Path) -> None:
    from csweep_mj.sim.scene import SceneError

    scene = load_scene(SCENES_DIR / "empty_room_cubicle.xml")
    route = load_route(ROUTES_DIR / "empty_room_lawnmower.json")
    out = tmp_path / "never.npz"
    with pytest.raises(SceneError, match=r"cubicle at \(0, 7.5"):
        # the second pose puts the cubicle through the north wall, off the floor
        collect(scene, route, [(-3.0, 3.0, 0.0), (0.0, 7.5, 0.0)], duration_s=3600, seed=0,
                out=out, move_every_s=600)
    assert not out.exists()


def test_the_step_cap_holds_below_an_evaluation_interval_in_both_phases(
    tiny_data: Path, tmp_path: Path
) -> None:
    config = replace(_short_training(), eval_interval_steps=100, decisions_per_reset=25)
    result = train_house(read_data(tiny_data), config, tmp_path / "p.pt", online_steps=75)
    assert result.steps == 125 and [e.step for e in result.evaluations] == [50, 100, 125]


def test_online_continuation_drives_stores_and_resumes_bit_for_bit(
    tiny_data: Path, tmp_path: Path
) -> None:
    data = read_data(tiny_data)
    config = replace(_short_training(), decisions_per_reset=25, patience=1)
    whole = train_house(data, config, tmp_path / "whole.pt", online_steps=100)
    # the offline phase stops at max_steps (50), the online phase runs 100 steps more
    assert whole.steps == 150 and [e.step for e in whole.evaluations] == [50, 100, 150]
    # the online phase ran all its steps, though its evaluations beat no earlier one
    assert max(e.dps for e in whole.evaluations[1:]) <= whole.evaluations[0].dps
    assert not whole.stopped_early
    offline = train_house(data, config, tmp_path / "offline.pt")
    assert offline.steps == 50
    state = torch.load(tmp_path / "whole.pt.resume", weights_only=True)
    assert state["online_from_step"] == 50
    assert len(state["online_data"]["action"]) == 100  # one stored transition per online step
    assert len(state["online_data"]["robot"]) == 100 + 4  # and a start state per segment

    with pytest.raises(KeyboardInterrupt):  # killed after the first online evaluation
        train_house(data, config, tmp_path / "broken.pt", online_steps=100,
                    progress=KillAfter(2))
    resumed = train_house(data, config, tmp_path / "broken.pt", online_steps=100)
    assert resumed.resumed_from_step == 100
    assert resumed.evaluations == whole.evaluations
    assert torch.equal(
        load_policy(tmp_path / "broken.pt").params, load_policy(tmp_path / "whole.pt").params
    )
    # another number of online steps is another command: its resume state is refused
    from csweep_mj.agents.errors import RLearningError

    with pytest.raises(RLearningError, match="another training command"):
        train_house(data, config, tmp_path / "broken.pt", online_steps=200)


def test_a_conservative_training_records_its_weight_and_resumes_only_with_it(
    tiny_data: Path, tmp_path: Path
) -> None:
    from csweep_mj.agents.errors import RLearningError

    data = read_data(tiny_data)
    config = _short_training()
    out = tmp_path / "cql.pt"
    train_house(data, config, out, conservative_weight=1.0)
    assert load_policy(out).metadata.world_details["conservative_weight"] == 1.0
    plain = tmp_path / "plain.pt"
    train_house(data, config, plain)
    assert not torch.equal(load_policy(out).params, load_policy(plain).params)
    with pytest.raises(RLearningError, match="another training command"):
        train_house(data, config, out, conservative_weight=0.0)


def test_collect_records_every_segment_on_one_clock(tmp_path: Path) -> None:
    import subprocess
    import sys

    from csweep_mj.record.reader import read_recording

    data, mcap = tmp_path / "d.npz", tmp_path / "d.mcap"
    subprocess.run(
        [sys.executable, "-m", "csweep_mj.cli", "house", "collect", "--scene",
         str(SCENES_DIR / "empty_room_cubicle.xml"), "--route",
         str(ROUTES_DIR / "empty_room_lawnmower.json"), "--cubicle-poses=-3,3,0;3,3,90",
         "--duration-s", "120", "--move-every-s", "60", "--resolution-m", "0.5",
         "--out", str(data), "--record", str(mcap)],
        check=True, capture_output=True, timeout=300,
    )
    recording = read_recording(mcap)
    # two segments of 60 s, one after the other: times keep rising, a costmap per segment
    assert recording.pose_t_s[0] == 0.0 and recording.pose_t_s[-1] == pytest.approx(120.0)
    assert np.all(np.diff(recording.pose_t_s) > 0)
    assert [c.t_s for c in recording.costmaps] == pytest.approx([0.0, 60.0])
    assert not np.array_equal(recording.costmaps[0].grid, recording.costmaps[1].grid)
    # the recorded goals are the data's decisions
    decisions = read_data(data).arrays["decision_action"]
    assert len(recording.goal_t_s) == int(np.count_nonzero(decisions >= 0))


def test_online_exploration_among_the_data_cells_draws_goals_and_starts_there_only(
    tiny_data: Path, tmp_path: Path
) -> None:
    data = read_data(tiny_data)
    chosen = replay_from_data(data).action_cells()
    config = replace(_short_training(), decisions_per_reset=25, epsilon_end=1.0)  # all random
    outside = {}
    for explore in ("free", "data"):
        out = tmp_path / f"{explore}.pt"
        train_house(data, config, out, online_steps=100, online_explore=explore)
        driven = torch.load(out.with_name(out.name + ".resume"), weights_only=True)["online_data"]
        starts = driven["robot"][:: 25 + 1].numpy()  # each segment's start, then its 25 steps
        cells = np.concatenate([driven["action"].numpy(), starts])
        outside[explore] = int(np.count_nonzero(~chosen[cells]))
        assert load_policy(out).metadata.world_details["data"]["online_explore"] == explore
    assert outside["data"] == 0 and outside["free"] > 0
