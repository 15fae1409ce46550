"""House training benchmarks: route-data collection speed and off-policy update rates.

* Collection (``csweep house collect``): simulated seconds per wall second of driving the
  empty room's route with the shipped policies' settings (0.25 m cells, actuator noise on),
  against raw ``mj_step`` of the same model in the same run.
* Updates (``csweep house train``): Deep R-learning updates per second at batch 32 on the grids
  the shipped policies use (the empty room at 0.25 m, 62 x 62 cells; the house at 0.25 m,
  120 x 120), against the paper's network on the house's full 300 x 300 costmap (0.1 m), at its
  best backend and thread count (1 or 2) measured in the same run.
* Backend: the compiled im2col backend that a CPU now takes at 120 x 120, against torch's
  convolutions (the conv backend) at their best thread count on the same grid and data.
"""

from __future__ import annotations

import time
from pathlib import Path
from tempfile import TemporaryDirectory

import mujoco
import torch

from csweep_mj.agents.offline import OfflineTrainer
from csweep_mj.agents.trainer import RLearningConfig
from csweep_mj.benchmarks import BenchRow, median_seconds
from csweep_mj.paths import ASSETS_DIR, SCENES_DIR
from csweep_mj.sim.costmap import CostmapConfig
from csweep_mj.sim.house_data import collect, read_data
from csweep_mj.sim.house_env import HouseConfig
from csweep_mj.sim.house_training import HouseWorldSpec, replay_from_data
from csweep_mj.sim.routes import load_route
from csweep_mj.sim.scene import load_scene

COLLECT_REALTIME_TARGET = 200.0
UPDATES_PER_S_TARGET = 20.0
SHIPPED_HOUSE = HouseConfig(
    costmap=CostmapConfig(resolution_m=0.25), wheel_speed_noise=0.1, stop_midway_prob=0.05
)
"""The settings of the shipped house policies' data (see ``policies/house``)."""
ROUTES = {
    "empty_room_cubicle.xml": ASSETS_DIR / "routes" / "empty_room_lawnmower.json",
    "house_default.xml": ASSETS_DIR / "routes" / "house_open_room_lawnmower.json",
}


def _collect(tmp: Path, scene: str, house: HouseConfig, sim_s: float, name: str) -> Path:
    out = tmp / f"{name}.npz"
    collect(
        load_scene(SCENES_DIR / scene),
        load_route(ROUTES[scene]),
        [],
        duration_s=sim_s,
        seed=0,
        out=out,
        config=house,
    )
    return out


def updates_per_s(
    tmp: Path, data_path: Path, threads: int, updates: int, repeats: int, backend: str = "auto"
) -> float:
    """Median updates per second of ``OfflineTrainer.update`` on ``data_path``'s transitions."""
    data = read_data(data_path)
    spec = HouseWorldSpec(scene=data.meta["scene"], house=data.house_config)
    config = RLearningConfig(world=spec, threads=threads, replay_dtype="float16", backend=backend)
    trainer = OfflineTrainer(
        config,
        replay_from_data(data, 2.0, "float16"),
        [spec.make()],
        tmp / "bench.pt",
        data_sha256="bench",
    )
    previous = torch.get_num_threads()
    torch.set_num_threads(1 if trainer.net.backend_for(trainer.device) == "im2col" else threads)
    try:

        def run() -> None:
            for _ in range(updates):
                trainer.update()

        return updates / median_seconds(run, repeats)
    finally:
        torch.set_num_threads(previous)


def rows(quick: bool) -> list[BenchRow]:
    """Collection's real-time factor and the update rates of the shipped grids."""
    sim_s, updates, repeats = (120.0, 10, 3) if quick else (600.0, 40, 5)
    with TemporaryDirectory() as name:
        tmp = Path(name)
        scene = load_scene(SCENES_DIR / "empty_room_cubicle.xml")
        model, data = scene.model, scene.data
        steps = round(sim_s / model.opt.timestep)

        def raw() -> None:
            mujoco.mj_resetData(model, data)
            scene.robot.set_wheel_speeds(data, 4.0, 8.0)
            mujoco.mj_step(model, data, nstep=steps)

        raw_rtf = sim_s / median_seconds(raw, repeats)
        start = time.perf_counter()
        room = _collect(tmp, "empty_room_cubicle.xml", SHIPPED_HOUSE, sim_s, "room")
        collect_rtf = sim_s / (time.perf_counter() - start)
        house = _collect(tmp, "house_default.xml", SHIPPED_HOUSE, 120.0, "house")
        full = _collect(tmp, "house_default.xml", HouseConfig(), 60.0, "full")
        reference = max(
            updates_per_s(tmp, full, t, max(3, updates // 8), 3, backend)
            for t in (1, 2)
            for backend in ("im2col", "conv")
        )
        room_rate = updates_per_s(tmp, room, 2, updates, repeats)
        house_rate = updates_per_s(tmp, house, 2, updates, repeats)
        house_conv = max(updates_per_s(tmp, house, t, updates, repeats, "conv") for t in (1, 2))
    reference_name = (
        "the paper's network on the house's full 300x300 costmap, best of 2 backends x 1-2 threads"
    )
    return [
        BenchRow(
            name="house.collect.realtime_factor.empty_room_0.25m_noisy",
            value=collect_rtf,
            unit="x real time",
            reference=raw_rtf,
            reference_name="raw mj_step of the same model",
            target=COLLECT_REALTIME_TARGET,
        ),
        BenchRow(
            name="house.train.updates_per_s.empty_room_62x62",
            value=room_rate,
            unit="updates/s",
            reference=reference,
            reference_name=reference_name,
            target=UPDATES_PER_S_TARGET,
        ),
        BenchRow(
            name="house.train.updates_per_s.house_120x120",
            value=house_rate,
            unit="updates/s",
            reference=reference,
            reference_name=reference_name,
            target=UPDATES_PER_S_TARGET,
        ),
        BenchRow(
            name="house.train.updates_per_s.house_120x120_backend",
            value=house_rate,
            unit="updates/s",
            reference=house_conv,
            reference_name="the conv backend (torch's convolutions), same grid, 1-2 threads",
        ),
    ]
