"""House-world speed: the SMDP with controller and detection in the loop, and recording cost.

References measured in the same run: the raw ``mj_step`` rate of the same composed model (the
issue asks the full loop to keep at least 60% of it, and 200x real time), and the same seeded run
without recording (recording may cost at most 10%). The house model's row
(``csweep_mj.sim.house_model``, the training world) counts its decisions per second against the
physics loop's, the same agent from the same seeded starts in the same scene at the model's
training cell size.
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import mujoco

from csweep_mj.benchmarks import BenchRow, median_seconds
from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.world import Agent
from csweep_mj.sim.costmap import CostmapConfig
from csweep_mj.sim.house_agents import make_house_agent
from csweep_mj.sim.house_env import HouseConfig, HouseWorld
from csweep_mj.sim.house_model import CubicleDraws, HouseModelWorld, ModelConfig
from csweep_mj.sim.scene import SCENES_DIR, load_scene

SCENE = SCENES_DIR / "house_default.xml"
REALTIME_TARGET = 200.0
RAW_FRACTION_TARGET = 0.6
RECORDING_OVERHEAD_TARGET = 0.10


def _run_seconds(world: HouseWorld, agent: Agent, sim_s: float, seed: int) -> float:
    """Wall seconds of ``sim_s`` simulated seconds of ``agent`` from a seeded start."""
    start = time.perf_counter()
    evaluate(world, agent, seed=seed, steps_s=sim_s)
    return time.perf_counter() - start


def _recorded_run_seconds(world: HouseWorld, agent: Agent, sim_s: float, seed: int) -> float:
    """The same run as ``_run_seconds``, recorded at the CLI's default settings."""
    from csweep_mj.record.house_recording import POSE_RATE_HZ, HouseRecorder
    from csweep_mj.record.writer import RecorderConfig, RunMetadata, RunRecorder

    scene = world.scene
    metadata = RunMetadata(SCENE.name, scene.mjcf_xml, (0.0, 0.0, 0.0), agent.name, "", seed, "")
    with (
        tempfile.TemporaryDirectory() as tmp,
        RunRecorder(
            Path(tmp) / "bench.mcap", metadata, RecorderConfig(pose_rate_hz=POSE_RATE_HZ)
        ) as recorder,
    ):
        world.observer = HouseRecorder(recorder)
        try:
            return _run_seconds(world, agent, sim_s, seed)
        finally:
            world.observer = None


MODEL_CELL_M = 0.4
"""The house model's training cell (``csweep house train --world model``'s default)."""


def _decisions_per_s(world: HouseWorld, sim_s: float, repeats: int) -> float:
    """Median decisions per wall second of the random agent over ``sim_s`` simulated seconds."""
    agent = make_house_agent("random", world, seed=0)
    rates = []
    for seed in range(repeats):
        start = time.perf_counter()
        decisions = evaluate(world, agent, seed=seed, steps_s=sim_s).decisions
        rates.append(decisions / (time.perf_counter() - start))
    return sorted(rates)[len(rates) // 2]


def model_rows(quick: bool) -> list[BenchRow]:
    """The house model's decisions per second against the physics loop's."""
    sim_s, repeats = (120.0, 3) if quick else (600.0, 5)
    house = HouseConfig(costmap=CostmapConfig(resolution_m=MODEL_CELL_M))
    fixed = ModelConfig(cubicle=CubicleDraws(randomize=False))
    physics = _decisions_per_s(HouseWorld(load_scene(SCENE), house), sim_s, repeats)
    model = HouseModelWorld(load_scene(SCENE), house, 0, fixed)
    return [
        BenchRow(
            name="house.model.decisions_per_s.random",
            value=_decisions_per_s(model, sim_s, repeats),
            unit="decisions/s",
            reference=physics,
            reference_name="the physics loop: same scene, cell, agent and seeds",
        )
    ]


def rows(quick: bool) -> list[BenchRow]:
    """Real-time factor of the house SMDP, its share of raw physics, and recording overhead."""
    sim_s, repeats = (60.0, 3) if quick else (300.0, 5)
    world = HouseWorld(load_scene(SCENE))
    model, data = world.scene.model, world.scene.data
    steps = round(sim_s / model.opt.timestep)

    def raw() -> None:
        world.reset(seed=0)
        world.scene.robot.set_wheel_speeds(data, 4.0, 8.0)
        mujoco.mj_step(model, data, nstep=steps)

    raw_rtf = sim_s / median_seconds(raw, repeats)
    # One agent for every run: its coarse decision grid is built once per costmap, as in a run.
    agent = make_house_agent("coverage", world, seed=0)
    _run_seconds(world, agent, sim_s, seed=0)
    loop = sorted(_run_seconds(world, agent, sim_s, seed=0) for _ in range(repeats))
    loop_rtf = sim_s / loop[len(loop) // 2]
    recorded = sorted(_recorded_run_seconds(world, agent, sim_s, seed=0) for _ in range(repeats))
    plain_s, recorded_s = loop[len(loop) // 2], recorded[len(recorded) // 2]
    return [
        BenchRow(
            name="house.realtime_factor.smdp_loop",
            value=loop_rtf,
            unit="x real time",
            reference=raw_rtf,
            reference_name="raw mj_step of the same model",
            target=REALTIME_TARGET,
        ),
        BenchRow(
            name="house.fraction_of_raw_physics",
            value=loop_rtf / raw_rtf,
            unit="fraction",
            target=RAW_FRACTION_TARGET,
        ),
        BenchRow(
            name="house.recording_overhead",
            value=recorded_s / plain_s - 1.0,
            unit="fraction",
            reference=plain_s,
            reference_name="same seeded run, not recorded (s)",
            target=RECORDING_OVERHEAD_TARGET,
            higher_is_better=False,
        ),
        *model_rows(quick),
    ]
