"""Raw physics speed of the composed house scene, against the bare experiment room.

Each timing runs a fixed number of ``mj_step`` calls in one C call (``nstep``) from a reset, with
the robot driving a tight circle near its start (three wheel / caster contacts, like a drive
through the house), so it measures MuJoCo alone, without any Python controller in the loop. The
reference is the same measurement on ``empty_room_cubicle.xml`` (one room, the cubicle, no
furniture): the ratio is what the rest of the house costs.
"""

from __future__ import annotations

import mujoco

from csweep_mj.benchmarks import BenchRow, median_seconds
from csweep_mj.sim.scene import SCENES_DIR, Scene, load_scene, reset_scene

HOUSE_SCENE = SCENES_DIR / "house_default.xml"
REFERENCE_SCENE = SCENES_DIR / "empty_room_cubicle.xml"
REALTIME_TARGET = 200.0
"""The issue's target (with the controller in the loop); raw physics has to beat it with room."""
CIRCLE_WHEEL_RADPS = (4.0, 8.0)
"""Left / right wheel speeds: a 0.5 m-radius left circle that stays clear of every wall."""


def _steps_per_s(scene: Scene, steps: int, repeats: int) -> float:
    """Median ``mj_step`` rate over ``repeats`` runs of ``steps`` steps from a reset."""

    def run() -> None:
        reset_scene(scene)
        scene.robot.set_wheel_speeds(scene.data, *CIRCLE_WHEEL_RADPS)
        mujoco.mj_step(scene.model, scene.data, nstep=steps)

    return steps / median_seconds(run, repeats=repeats)


def rows(quick: bool) -> list[BenchRow]:
    """Steps per second and real-time factor of the default house, against the bare room.

    Args:
        quick: fewer and shorter runs (for a smoke test), same rows.

    Returns:
        ``physics.mj_step_per_s.house_default`` and ``physics.realtime_factor.house_default``.
    """
    steps, repeats = (2_000, 3) if quick else (20_000, 7)
    house, room = load_scene(HOUSE_SCENE), load_scene(REFERENCE_SCENE)
    house_rate = _steps_per_s(house, steps, repeats)
    room_rate = _steps_per_s(room, steps, repeats)
    timestep_s = house.model.opt.timestep
    reference_name = f"{REFERENCE_SCENE.name}, same robot and timestep"
    return [
        BenchRow(
            name="physics.mj_step_per_s.house_default",
            value=house_rate,
            unit="steps/s",
            reference=room_rate,
            reference_name=reference_name,
        ),
        BenchRow(
            name="physics.realtime_factor.house_default",
            value=house_rate * timestep_s,
            unit="sim s / wall s",
            reference=room_rate * room.model.opt.timestep,
            reference_name=reference_name,
            target=REALTIME_TARGET,
        ),
    ]
