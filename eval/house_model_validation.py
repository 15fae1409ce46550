"""The house model against physics: the same agents and policies, poses and seeds, in both.

Every pose x agent x seed runs twice, under MuJoCo physics and in the house model
(``csweep_mj.sim.house_model``, the cubicle fixed at the pose), with the same house settings
(cell size, actuator noise). Prints one Markdown table, a row per run: DPS in both and the
model's difference, each source's detections, decisions and distance in both; and the median
absolute DPS difference. Writes every row to ``--out`` (JSON).

    .venv/bin/python eval/house_model_validation.py --scene assets/scenes/house_default.xml \\
        --policy policies/house/house_dependent.pt --poses="-7.5,7.5,0;-11,4,-90" \\
        --out eval/house_model/validation_house_dependent.json
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np

from csweep_mj.agents.checkpoint import atomic_write
from csweep_mj.experiments.furniture import HouseRun, agent_house, pose_label, run_house
from csweep_mj.sim.costmap import CostmapConfig
from csweep_mj.sim.house_agents import PolicyHouse
from csweep_mj.sim.house_env import HouseConfig


def parse_poses(text: str) -> list[tuple[float, float, float]]:
    """``X,Y,YAW;...`` (metres, degrees) as radians."""
    out = []
    for part in text.split(";"):
        x, y, yaw = (float(v) for v in part.split(","))
        out.append((x, y, float(np.radians(yaw))))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scene", required=True)
    parser.add_argument("--policy", default=None, help="a dps-max policy (adds the agent)")
    parser.add_argument("--poses", type=parse_poses, required=True)
    parser.add_argument("--agents", default="adt-greedy,coverage")
    parser.add_argument("--seeds", default="0,1")
    parser.add_argument("--duration-s", type=float, default=1200.0)
    parser.add_argument("--resolution-m", type=float, default=None, help="default: the policy's")
    parser.add_argument("--out", type=Path, required=True, help="the rows, JSON")
    args = parser.parse_args()
    agents = [a for a in args.agents.split(",") if a]
    resolution = args.resolution_m
    wait_action = True
    if args.policy is not None:
        agents.insert(0, "dps-max")
        trained = PolicyHouse.of(args.policy)
        resolution = resolution or trained.resolution_m
        wait_action = trained.wait_action
    house = HouseConfig(
        wheel_speed_noise=0.1,
        stop_midway_prob=0.05,
        wait_action=wait_action,
        costmap=CostmapConfig(resolution_m=resolution or CostmapConfig().resolution_m),
    )
    rows = []
    for pose in args.poses:
        for agent in agents:
            for seed in (int(s) for s in args.seeds.split(",")):
                pair = {
                    world: run_house(
                        HouseRun(
                            scene=args.scene,
                            pose=pose,
                            agent=agent,
                            seed=seed,
                            duration_s=args.duration_s,
                            policy=args.policy if agent == "dps-max" else None,
                            house=agent_house(agent, house),
                            world=world,
                        )
                    )
                    for world in ("physics", "model")
                }
                rows.append({"pose": list(pose), "agent": agent, "seed": seed, **pair})
    atomic_write(args.out, lambda f: f.write(json.dumps(rows, indent=1).encode()))
    names = [s["name"] for s in rows[0]["physics"]["sources"]]
    print(
        "| pose | agent | seed | DPS physics | DPS model | difference | "
        + " | ".join(f"det. {n} (physics / model)" for n in names)
        + " | decisions (physics / model) | distance m (physics / model) |"
    )
    print("|" + "---|" * (8 + len(names)))
    differences = []
    for r in rows:
        p, m = r["physics"], r["model"]
        diff = (m["dps"] - p["dps"]) / p["dps"] if p["dps"] > 0 else float("nan")
        differences.append(diff)
        dets = " | ".join(
            f"{a['detections']} / {b['detections']}"
            for a, b in zip(p["sources"], m["sources"], strict=True)
        )
        print(
            f"| {pose_label(tuple(r['pose']))} | {r['agent']} | {r['seed']} | {p['dps']:.4f} | "
            f"{m['dps']:.4f} | {diff:+.1%} | {dets} | {p['decisions']} / {m['decisions']} | "
            f"{p['distance_m']:.0f} / {m['distance_m']:.0f} |"
        )
    finite = np.abs([d for d in differences if np.isfinite(d)])
    print(
        f"\nmedian |DPS difference| {np.median(finite):.1%}, within 15%: "
        f"{np.mean(finite <= 0.15):.0%} of {len(finite)} runs"
    )


if __name__ == "__main__":
    main()
