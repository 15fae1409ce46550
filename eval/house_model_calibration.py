"""Calibrates the house model's drive times on physics (``csweep_mj.sim.house_model.DriveTime``).

In every scene the project ships, the physics robot drives to random goals (uniform among the
valid cells) from seeded starts; for each drive, the smoothed path's length ``L`` and its
heading changes ``theta`` (the first heading against the robot's, then at every waypoint) are
read from the plan (``HouseWorld.planned_path``) and the drive's duration from the step. The
arrived drives without noise give the least-squares fit ``duration = a L + b theta + c``; the
drives with wheel noise (no stops: those the model draws itself) give the relative spread that
the noise adds to their durations about the fit (``sqrt(sd_noisy^2 - sd_exact^2)``), per unit
of noise. Writes ``OUT/calibration.json`` (the fit, its
residuals per scene and noise setting, every drive) and prints the Markdown tables of
``eval/house_model.md``.

    .venv/bin/python eval/house_model_calibration.py --out eval/house_model
"""

from __future__ import annotations

import argparse
import json
from dataclasses import replace
from pathlib import Path

import numpy as np

from csweep_mj.agents.checkpoint import atomic_write
from csweep_mj.sim.costmap import CostmapConfig
from csweep_mj.sim.house_env import HouseConfig, HouseWorld
from csweep_mj.sim.house_model import PathGeometry
from csweep_mj.sim.scene import load_scene, scene_files

NOISE = 0.1
"""The wheel noise of the noisy drives (the furniture tables' ``--wheel-noise``)."""


def drives(scene: Path, resolution_m: float, noise: float, n: int, seed: int) -> list[dict]:
    """``n`` drives to random goals in ``scene`` (a new seeded start every 10 drives)."""
    config = HouseConfig(
        wheel_speed_noise=noise, costmap=replace(CostmapConfig(), resolution_m=resolution_m)
    )
    world = HouseWorld(load_scene(scene), config)
    rng = np.random.default_rng(seed)
    out = []
    for i in range(n):
        if i % 10 == 0:
            _, info = world.reset(seed=seed * 1000 + i)
        valid = np.flatnonzero(info["action_mask"])
        goal = int(valid[rng.integers(valid.size)])
        if goal == world.robot_cell:
            continue
        path = PathGeometry.of(world.planned_path(goal), world.robot_xy_yaw()[2])
        _, _, _, _, info = world.step(goal)
        out.append(
            {
                "scene": scene.name,
                "resolution_m": resolution_m,
                "noise": noise,
                "length_m": path.length_m,
                "turn_rad": path.turn_rad,
                "duration_s": float(info["duration_s"]),
                "status": info["status"],
            }
        )
    return out


def fit(rows: list[dict]) -> np.ndarray:
    """``(a, b, c)`` of the least-squares fit ``duration = a L + b theta + c``."""
    x = np.array([[r["length_m"], r["turn_rad"], 1.0] for r in rows])
    y = np.array([r["duration_s"] for r in rows])
    return np.linalg.lstsq(x, y, rcond=None)[0]


def residuals(rows: list[dict], coef: np.ndarray) -> dict[str, float]:
    """How far the fit misses ``rows``: seconds and fractions of the duration."""
    x = np.array([[r["length_m"], r["turn_rad"], 1.0] for r in rows])
    y = np.array([r["duration_s"] for r in rows])
    predicted = x @ coef
    error = y - predicted
    return {
        "drives": len(rows),
        "mean_s": float(error.mean()),
        "rms_s": float(np.sqrt(np.mean(error**2))),
        "max_abs_s": float(np.abs(error).max()),
        "relative_mean": float(np.mean(error / predicted)),
        "relative_sd": float(np.std(error / predicted)),
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--out", type=Path, required=True, help="folder of calibration.json")
    parser.add_argument("--drives", type=int, default=60, help="drives per scene and setting")
    parser.add_argument("--resolutions", default="0.4,0.25", help="cell sizes, m")
    parser.add_argument(
        "--refit", type=Path, default=None, help="fit the drives of this calibration.json again"
    )
    args = parser.parse_args()
    resolutions = [float(v) for v in args.resolutions.split(",")]
    rows = []
    if args.refit is not None:
        rows = json.loads(args.refit.read_text())["drives"]
    else:
        for scene in scene_files():
            for res in resolutions:
                for noise in (0.0, NOISE):
                    rows += drives(scene, res, noise, args.drives, seed=1)
    arrived = [r for r in rows if r["status"] == "arrived"]
    exact = [r for r in arrived if r["noise"] == 0]
    coef = fit(exact)
    groups = {}
    for r in arrived:
        key = f"{r['scene']} {r['resolution_m']:g} m noise {r['noise']:g}"
        groups.setdefault(key, []).append(r)
    table = {key: residuals(rs, coef) for key, rs in sorted(groups.items())}
    noisy = residuals([r for r in arrived if r["noise"] == NOISE], coef)
    exact_residuals = residuals(exact, coef)
    added = max(noisy["relative_sd"] ** 2 - exact_residuals["relative_sd"] ** 2, 0.0)
    result = {
        "fit": {
            "seconds_per_m": float(coef[0]),
            "seconds_per_rad": float(coef[1]),
            "overhead_s": float(coef[2]),
            "sd_per_noise": float(np.sqrt(added)) / NOISE,
        },
        "exact": exact_residuals,
        "noisy": noisy,
        "arrived_share": len(arrived) / len(rows),
        "groups": table,
        "drives": rows,
    }
    args.out.mkdir(parents=True, exist_ok=True)
    text = json.dumps(result, indent=1)
    atomic_write(args.out / "calibration.json", lambda f: f.write(text.encode()))
    f = result["fit"]
    print(
        f"duration_s = {f['seconds_per_m']:.4f} L + {f['seconds_per_rad']:.4f} theta + "
        f"{f['overhead_s']:.3f} (s); wheel noise: relative sd {f['sd_per_noise']:.3f} per unit"
    )
    print(f"arrived: {result['arrived_share']:.1%} of {len(rows)} drives\n")
    head = ("scene, cell, wheel noise", "drives", "mean (s)", "RMS (s)", "max abs (s)")
    print("| " + " | ".join((*head, "rel. mean", "rel. sd")) + " |")
    print("|---|---|---|---|---|---|---|")
    for key, r in table.items():
        print(
            f"| {key} | {r['drives']} | {r['mean_s']:+.2f} | {r['rms_s']:.2f} | "
            f"{r['max_abs_s']:.2f} | {r['relative_mean']:+.3f} | {r['relative_sd']:.3f} |"
        )


if __name__ == "__main__":
    main()
