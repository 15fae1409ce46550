"""A team robot's own transitions (``csweep_mj.agents.own_transitions``, beyond the paper): each
robot's decision to its own next, with its own detections, in a buffer that keeps their states."""

import itertools
import json
import subprocess
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from csweep_mj.agents.checkpoint import load_policy
from csweep_mj.agents.errors import RLearningError
from csweep_mj.agents.own_transitions import OwnTransitions, obs_capacity
from csweep_mj.agents.replay import ReplayBuffer
from csweep_mj.agents.resume import config_text, same_config
from csweep_mj.agents.trainer import RLearningConfig
from csweep_mj.core.gridworld import GridWorldSpec
from csweep_mj.core.team_gridworld import TeamGridWorld

ROOM = Path(__file__).parent / "data" / "tiny_cubicle_room.xml"


def stored(buffer: ReplayBuffer) -> list[tuple[int, int, int, float, float]]:
    """Every transition the buffer can draw: (state, next state, action, detections, s)."""
    n = buffer.sizes[1]
    rows = [i % buffer.capacity for i in range(n - len(buffer), n)]
    return [
        (int(buffer._obs_id[r]), int(buffer._next_id[r]), int(buffer._action[r]),
         float(buffer._detections[r]), float(buffer._duration[r]))
        for r in rows
    ]


def test_each_robot_s_transition_runs_from_its_decision_to_its_next_with_its_own_finds():
    base = GridWorldSpec(events="periodic", bound=1, instance=2).make()
    world = TeamGridWorld(base.grid_map, base.event_spec, 3, team_channel=True)
    buffer = ReplayBuffer(10_000, world.grid_shape, 4)
    own = OwnTransitions(buffer)
    rng = np.random.default_rng(0)
    obs, info = world.reset(seed=1)
    own.begin(obs, info, None)
    # The run as the world tells it, state by state (state 0 is the reset's).
    deciders, cells, clock, credited = [info["robot"]], [info["robot_cells"]], [world.time_s], [
        info["robot_detections"]]
    actions = []
    for _ in range(300):
        action = int(rng.choice(np.flatnonzero(info["action_mask"])))
        actions.append(action)
        own.decided(action)
        obs, _, _, _, info = world.step(action)
        own.stepped(obs, info, None)
        deciders.append(info["robot"])
        cells.append(info["robot_cells"])
        clock.append(world.time_s)
        credited.append(info["robot_detections"])
    expected = set()
    for k in range(3):
        mine = [s for s in range(301) if deciders[s] == k]
        for a, b in itertools.pairwise(mine):
            found = int(credited[b][k] - credited[a][k])
            expected.add((a, b, actions[a], float(found), float(np.float32(clock[b] - clock[a]))))
    assert set(stored(buffer)) == expected
    assert len(expected) >= 300 - 3  # every step closes a robot's decision but its first
    for a, b, *_ in expected:  # both ends are the deciding robot's own seat
        k = deciders[a]
        assert buffer._robot[a] == cells[a][k] and buffer._robot[b] == cells[b][k]
    assert sum(e[3] for e in expected) > 0  # detections were credited


@settings(max_examples=40, deadline=None)
@given(
    n_robots=st.integers(2, 4),
    per_run=st.integers(4, 9),
    capacity=st.integers(5, 40),
    deciders=st.lists(st.integers(0, 3), min_size=20, max_size=200),
)
def test_the_states_a_kept_own_transition_names_are_never_overwritten(
    n_robots, per_run, capacity, deciders
):
    shape = (3, 3)
    buffer = ReplayBuffer(capacity, shape, 3, obs_capacity(capacity, per_run, n_robots))
    own = OwnTransitions(buffer)
    serial = 0

    def seat(robot: int) -> tuple[np.ndarray, dict]:
        nonlocal serial
        obs = np.zeros((3, *shape), dtype=np.float32)
        obs[1].flat[robot] = 1.0
        obs[2] = serial  # which state this is, to read back
        serial += 1
        info = {"action_mask": np.ones(9, dtype=bool), "robot": robot,
                "robot_detections": np.zeros(n_robots), "duration_s": 1.0}
        return obs, info

    for step, who in enumerate(deciders):
        if step % per_run == 0:
            own.begin(*seat(0), None)
        own.decided(step % 9)
        own.stepped(*seat(who % n_robots), None)
        ids = np.array([t[:2] for t in stored(buffer)], dtype=np.int64).reshape(-1)
        if ids.size:
            out = np.empty((ids.size, 3, *shape), dtype=np.float32)
            buffer._decode(ids, out, np.empty((ids.size, 9), dtype=bool))
            assert np.array_equal(out[:, 2, 0, 0], ids.astype(np.float32))


def test_a_resume_file_written_before_a_setting_existed_resumes_only_at_its_default():
    config = RLearningConfig(world=GridWorldSpec(), reward="smdp-rate")
    before = json.loads(config_text(config))
    del before["team_transitions"]
    assert same_config(json.dumps(before), config)
    assert not same_config(json.dumps(before), replace(config, team_transitions="own"))
    assert not same_config(json.dumps(before), replace(config, learning_rate=1e-3))


def test_a_resume_file_written_before_a_world_setting_existed_resumes_only_at_its_default():
    config = RLearningConfig(world=GridWorldSpec(events="binomial", bound=6))
    before = json.loads(config_text(config))
    del before["world"]["team_exclusion"]
    assert same_config(json.dumps(before), config)
    world = replace(config.world, robots=2, team_exclusion=True)
    assert not same_config(json.dumps(before), replace(config, world=world))
    other_bound = replace(config, world=replace(config.world, bound=3))
    assert not same_config(json.dumps(before), other_bound)
    before["world"]["unknown_setting"] = 1
    assert not same_config(json.dumps(before), config)


def test_own_transitions_need_the_smdp_rate_reward_a_team_and_no_branches():
    with pytest.raises(RLearningError, match="smdp-rate"):
        RLearningConfig(team_transitions="own")
    with pytest.raises(RLearningError, match="no branches"):
        RLearningConfig(team_transitions="own", reward="smdp-rate", branches=2)
    with pytest.raises(RLearningError, match="unknown team transitions"):
        RLearningConfig(team_transitions="mine")


def csweep(*args):
    return subprocess.run([sys.executable, "-m", "csweep_mj.cli", *args], capture_output=True,
                          text=True, check=False)


TRAIN = ["house", "train", "--world", "model", "--scene", str(ROOM), "--resolution-m", "0.4",
         "--no-wait", "--max-steps", "1100", "--eval-interval", "1100", "--eval-duration-s",
         "30", "--eval-poses=1,1,0", "--physics-check-s", "30", "--threads", "1"]


def test_a_team_trains_on_its_robots_own_transitions_in_the_house_model(tmp_path):
    out = tmp_path / "team.pt"
    done = csweep(*TRAIN, "--robots", "2", "--team-channel", "--team-transitions", "own",
                  "--reward", "smdp-rate", "--out", str(out))
    assert done.returncode == 0, done.stderr
    metadata = load_policy(out).metadata
    assert "--team-transitions own" in metadata.command and metadata.training_steps == 1100
    assert metadata.rho > 0  # updates past learning_starts moved rho to a robot's finds


@pytest.mark.parametrize("args, fragment", [
    (["--robots", "2", "--team-transitions", "own"], "smdp-rate reward"),
    (["--team-transitions", "own", "--reward", "smdp-rate"], "needs a team"),
    (["--robots", "2", "--team-transitions", "own", "--reward", "smdp-rate", "--branches", "1"],
     "no branches"),
])
def test_hostile_own_transition_flags_give_one_line_and_exit_2(tmp_path, args, fragment):
    done = csweep(*TRAIN, "--out", str(tmp_path / "p.pt"), *args)
    assert done.returncode == 2 and done.stderr.count("\n") == 1, done.stderr
    assert fragment in done.stderr and not (tmp_path / "p.pt").exists()
