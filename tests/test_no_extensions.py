"""Without the compiled extensions (not built, or CSWEEP_NO_EXT=1): the same results."""

import json
import os
import subprocess
import sys

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

from csweep_mj.sim import _astar, astar_reference

GRIDS = arrays(np.uint8, st.tuples(st.integers(2, 14), st.integers(2, 14)),
               elements=st.sampled_from([0, 0, 0, 1]))


@settings(max_examples=150, deadline=None)
@given(GRIDS, st.data())
def test_the_pure_search_finds_the_compiled_path_and_counts(grid, data):
    height, width = grid.shape
    free = np.flatnonzero(grid.ravel() == 0)
    if free.size == 0:
        return
    start, goal = (int(data.draw(st.sampled_from(free.tolist()))) for _ in range(2))
    want = _astar.search(grid.tobytes(), height, width, start, goal)
    assert astar_reference.search(grid.tobytes(), height, width, start, goal) == want


@settings(max_examples=150, deadline=None)
@given(GRIDS, st.data())
def test_the_pure_line_of_sight_agrees_with_the_compiled_one(grid, data):
    height, width = grid.shape
    r0, r1 = (data.draw(st.integers(0, height - 1)) for _ in range(2))
    c0, c1 = (data.draw(st.integers(0, width - 1)) for _ in range(2))
    args = (grid.tobytes(), height, width, r0, c0, r1, c1)
    assert astar_reference.line_of_sight(*args) == _astar.line_of_sight(*args)


def test_the_replay_buffer_decodes_the_same_batches_without_its_kernel(monkeypatch):
    from csweep_mj.agents import replay
    from csweep_mj.core.gridworld import make_gridworld

    world = make_gridworld("person", 1, 0, person_channel=True)  # 4 channels
    channels, height, width = world.observation_space.shape
    buffer = replay.ReplayBuffer(64, (height, width), channels, dtype=np.float16)
    obs, info = world.reset(seed=0)
    buffer.begin(obs, info["action_mask"])
    rng = np.random.default_rng(1)
    for _ in range(40):
        action = int(rng.choice(np.flatnonzero(info["action_mask"])))
        obs, reward, _, _, info = world.step(action)
        buffer.add(action, reward, float(info["detections"]), float(info["duration_s"]), obs,
                   info["action_mask"])
    ids = np.arange(30, dtype=np.int64)
    want = np.empty((ids.size, channels, height, width), np.float32)
    want_free = np.empty((ids.size, height * width), bool)
    buffer._decode(ids, want, want_free)
    monkeypatch.setattr(replay, "_replay_kernels", None)
    got, got_free = np.empty_like(want), np.empty_like(want_free)
    buffer._decode(ids, got, got_free)
    np.testing.assert_array_equal(got, want)
    np.testing.assert_array_equal(got_free, want_free)


TRAIN = """
import json, sys, tempfile
from pathlib import Path
import torch
from csweep_mj.agents.trainer import RLearningConfig, train
from csweep_mj.core.gridworld import GridWorldSpec
from csweep_mj.agents.checkpoint import load_policy
from csweep_mj.agents import qnet
config = RLearningConfig(world=GridWorldSpec(events="periodic", bound=1, instance=0),
                         learning_starts=100, max_steps=400, eval_interval_steps=400,
                         eval_duration_s=200.0, buffer_size=2000, threads=1)
with tempfile.TemporaryDirectory() as tmp:
    result = train(config, Path(tmp) / "p.pt")
    params = load_policy(result.policy_path).params
print(json.dumps({"params": params.tolist(), "compiled": qnet._qnet_kernels is not None}))
"""


def _trained(no_ext: bool) -> tuple[np.ndarray, bool]:
    env = {**os.environ, "CSWEEP_NO_EXT": "1" if no_ext else "0"}
    done = subprocess.run([sys.executable, "-c", TRAIN], capture_output=True, text=True,
                          check=False, env=env)
    assert done.returncode == 0, done.stderr[-3000:]
    out = json.loads(done.stdout)
    return np.array(out["params"]), out["compiled"]


def test_a_short_training_gives_the_same_parameters_without_the_extensions():
    with_ext, compiled = _trained(no_ext=False)
    without, compiled_off = _trained(no_ext=True)
    assert compiled and not compiled_off
    np.testing.assert_allclose(without, with_ext, rtol=1e-4, atol=1e-5)


def test_the_im2col_backend_says_what_it_needs_when_the_kernels_are_off(monkeypatch):
    from csweep_mj.agents import qnet

    monkeypatch.setattr(qnet, "_qnet_kernels", None)
    with pytest.raises(qnet.QNetError, match="compiled kernels"):
        qnet.QNet((20, 20), 3, backend="im2col")
    assert qnet.QNet((20, 20), 3).backend_for(qnet.torch.device("cpu")) == "conv"
