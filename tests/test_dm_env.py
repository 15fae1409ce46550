"""The dm_env side of every world: dm_env's own conformance tests, and the same run as Gymnasium."""

import unittest

import numpy as np
from dm_env import StepType, test_utils

from csweep_mj.core.dm_env_world import DmEnvWorld
from csweep_mj.core.gridworld import make_gridworld
from csweep_mj.sim.house_env import HouseWorld
from csweep_mj.sim.scene import SCENES_DIR, load_scene


class GridWorldConformance(test_utils.EnvironmentTestMixin, unittest.TestCase):
    def make_object_under_test(self):
        return DmEnvWorld(make_gridworld("periodic", 1, 0), seed=3, time_limit_s=12.0)


class PersonGridWorldConformance(test_utils.EnvironmentTestMixin, unittest.TestCase):
    def make_object_under_test(self):
        world = make_gridworld("person", 1, 0, person_channel=True)
        return DmEnvWorld(world, seed=0, time_limit_s=12.0)


class HouseConformance(test_utils.EnvironmentTestMixin, unittest.TestCase):
    def make_object_under_test(self):
        return DmEnvWorld(HouseWorld(load_scene(SCENES_DIR / "house_default.xml")), seed=1,
                          time_limit_s=60.0)

    def make_action_sequence(self):
        free = np.flatnonzero(self.environment.reset().observation["action_mask"])
        rng = np.random.default_rng(0)
        for _ in range(6):
            yield int(rng.choice(free))


def test_a_dm_env_run_is_the_gymnasium_run_step_for_step():
    gym_world = make_gridworld("binomial", 1, 2)
    dm_world = DmEnvWorld(make_gridworld("binomial", 1, 2), seed=5, time_limit_s=300.0)
    obs, info = gym_world.reset(seed=5, options={"time_limit_s": 300.0})
    step = dm_world.reset()
    rng = np.random.default_rng(1)
    steps = 0
    while step.step_type is not StepType.LAST:
        np.testing.assert_array_equal(step.observation["grid"], obs)
        np.testing.assert_array_equal(step.observation["action_mask"], info["action_mask"])
        action = int(rng.choice(np.flatnonzero(info["action_mask"])))
        obs, reward, _, truncated, info = gym_world.step(action)
        step = dm_world.step(action)
        assert step.reward == reward and step.discount == 1.0
        assert (step.step_type is StepType.LAST) == truncated
        steps += 1
    assert steps > 5 and step.observation["time_s"] == 300.0
    assert dm_world.step(0).step_type is StepType.FIRST  # the next run
