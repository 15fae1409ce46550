"""House-world speed: the SMDP with controller and detection in the loop, and recording cost.

References measured in the same run: the raw ``mj_step`` rate of the same composed model (the
issue asks the full loop to keep at least 60% of it, and 200x real time), and the same seeded run
without recording (recording may cost at most 10%).
"""

from __future__ import annotations

import tempfile
import time
from pathlib import Path

import mujoco

from csweep_mj.agents import make_agent
from csweep_mj.benchmarks import BenchRow, median_seconds
from csweep_mj.sim.house_env import HouseWorld
from csweep_mj.sim.scene import SCENES_DIR, load_scene

SCENE = SCENES_DIR / "house_default.xml"
REALTIME_TARGET = 200.0
RAW_FRACTION_TARGET = 0.6
RECORDING_OVERHEAD_TARGET = 0.10


def _run_seconds(world: HouseWorld, sim_s: float, seed: int) -> float:
    """Wall seconds of ``sim_s`` simulated seconds of a coverage patrol from a seeded start."""
    agent = make_agent("coverage", world, seed=seed)
    obs, info = world.reset(seed=seed, options={"time_limit_s": sim_s})
    agent.reset(obs, info)
    start = time.perf_counter()
    truncated = False
    while not truncated:
        action = agent.act(obs, info)
        obs, reward, _, truncated, info = world.step(action)
        agent.observe(action, reward, obs, info)
    return time.perf_counter() - start


def _recorded_run_seconds(sim_s: float, seed: int) -> float:
    from csweep_mj.record.house_recording import POSE_RATE_HZ, HouseRecorder
    from csweep_mj.record.writer import RecorderConfig, RunMetadata, RunRecorder

    scene = load_scene(SCENE)
    world = HouseWorld(scene)
    metadata = RunMetadata(SCENE.name, scene.mjcf_xml, (0.0, 0.0, 0.0), "coverage", "", seed, "")
    with (
        tempfile.TemporaryDirectory() as tmp,
        RunRecorder(
            Path(tmp) / "bench.mcap", metadata, RecorderConfig(pose_rate_hz=POSE_RATE_HZ)
        ) as recorder,
    ):
        world.observer = HouseRecorder(recorder)
        return _run_seconds(world, sim_s, seed)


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
    loop = sorted(_run_seconds(world, sim_s, seed=0) for _ in range(repeats))
    loop_rtf = sim_s / loop[len(loop) // 2]
    recorded = sorted(_recorded_run_seconds(sim_s, seed=0) for _ in range(repeats))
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
    ]
