"""The go/no-go check of a house policy: does its Q-map place the desk at held-out poses?

For each cubicle pose, the house model (``csweep_mj.sim.house_model``, the cubicle fixed there)
gives ``--states`` states: a seeded start, then 0 to 9 random decisions, so that the robot's
cell and the uncertainty channel vary. In each state the policy's Q-map is read over the valid
goals outside every fixed source's reach (farther than the detection radius, 2 m, from it), and
its argmax compared with the desk's source (the sources on the cubicle). Prints, per pose, the
share of states whose argmax lies within ``--within-m`` (2 m) of the desk and the median
distance; "most states" (a share above 0.5) passes.

    .venv/bin/python eval/house_model_probe.py runs/house.pt \
        --scene assets/scenes/house_default.xml --poses="-11,4,-90;-4,11,90" \
        [--resume runs/house.pt.resume]

``--resume`` reads the weights a training holds now (its resume file) instead of the kept ones.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace

import numpy as np
import torch

from csweep_mj.agents.checkpoint import load_policy
from csweep_mj.agents.dps_max import DpsMaxAgent
from csweep_mj.sim.costmap import CostmapConfig
from csweep_mj.sim.house_env import FURNITURE_CHANNEL, HouseConfig
from csweep_mj.sim.house_model import CubicleDraws, HouseModelWorld, ModelConfig
from csweep_mj.sim.scene import Pose2D, event_sources, load_scene


def parse_poses(text: str) -> list[tuple[float, float, float]]:
    """``X,Y,YAW;...`` (metres, degrees) as radians."""
    poses = []
    for part in text.split(";"):
        x, y, yaw = (float(v) for v in part.split(","))
        poses.append((x, y, float(np.radians(yaw))))
    return poses


def probe(agent: DpsMaxAgent, world: HouseModelWorld, states: int, within_m: float) -> dict:
    """The share of ``states`` states whose argmax lies within ``within_m`` of the desk."""
    sources = event_sources(world.scene)
    rng = np.random.default_rng(0)
    height, width = world.grid_shape
    rows, cols = np.divmod(np.arange(height * width), width)
    (ox, oy), res = world.costmap.origin_xy_m, world.resolution_m
    xy = np.stack([ox + (cols + 0.5) * res, oy + (rows + 0.5) * res])
    distances = []
    for i in range(states):
        obs, info = world.reset(seed=i)
        for _ in range(int(rng.integers(10))):
            valid = np.flatnonzero(info["action_mask"])
            obs, _, _, _, info = world.step(int(valid[rng.integers(valid.size)]))
        allowed = info["action_mask"].copy()
        for s in sources:
            if not s.on_cubicle:
                allowed &= np.hypot(xy[0] - s.position_m[0], xy[1] - s.position_m[1]) > 2.0
        q = agent.q_values(obs).numpy()
        best = int(np.flatnonzero(allowed)[np.argmax(q[allowed])])
        desk = [s.position_m for s in sources if s.on_cubicle]
        distances.append(min(np.hypot(xy[0, best] - d[0], xy[1, best] - d[1]) for d in desk))
    distances = np.array(distances)
    return {
        "states": states,
        "share_within": float(np.mean(distances <= within_m)),
        "median_distance_m": float(np.median(distances)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("policy", help="a house policy file")
    parser.add_argument("--resume", default=None, help="take the weights of this resume file")
    parser.add_argument("--scene", required=True)
    parser.add_argument("--poses", type=parse_poses, required=True)
    parser.add_argument("--states", type=int, default=20)
    parser.add_argument("--within-m", type=float, default=2.0)
    args = parser.parse_args()
    policy = load_policy(args.policy)
    if args.resume is not None:
        record = torch.load(args.resume, map_location="cpu", weights_only=True)
        policy = replace(policy, params=record["instances"][0]["params"])
    trained = policy.metadata.world
    house = HouseConfig(
        furniture_channel=trained.channels == FURNITURE_CHANNEL + 1,
        costmap=replace(CostmapConfig(), resolution_m=trained.resolution_m),
    )
    fixed = ModelConfig(cubicle=CubicleDraws(randomize=False))
    rows = {}
    for pose in args.poses:
        world = HouseModelWorld(load_scene(args.scene, cubicle_pose=Pose2D(*pose)), house, 0, fixed)
        result = probe(DpsMaxAgent.from_policy(world, policy), world, args.states, args.within_m)
        rows[f"{pose[0]:g},{pose[1]:g},{np.degrees(pose[2]):.0f}"] = result
    print(json.dumps(rows, indent=1))


if __name__ == "__main__":
    main()
