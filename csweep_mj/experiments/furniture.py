"""The paper's furniture experiment (section V-C): every cubicle pose x agent x seed in the house.

``run_house`` is one run: the scene with the cubicle at a pose, an agent
(``csweep_mj.sim.house_agents``), ``csweep_mj.core.evaluation.evaluate``, and the run's fields
(``csweep_mj.sim.house_measures.run_fields``: DPS, ADT, per-source detections,
``goals_near_cubicle``, distance, failures), optionally recorded as MCAP. ``run_grid`` sends the
runs of a ``FurnitureGrid`` to worker processes (``experiments.pool``) and returns their rows in
the grid's order, whatever order they finish in. ``write_outputs`` writes ``results.json``, the
Markdown table ``results.md`` and ``figure4.png``: the paper's Figure 4 for these poses, one panel
per pose with the first seed's greedy path (the first agent's) in black and the event sources in
orange, each panel labelled with its pose and whether the policy saw it in training.

Every figure run is recorded (under ``runs/`` in the output folder), since the panels are drawn
from recordings; ``record`` records the others too.
"""

from __future__ import annotations

import contextlib
import functools
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np

from csweep_mj.agents.checkpoint import load_policy
from csweep_mj.core.evaluation import evaluate
from csweep_mj.core.files import atomic_write
from csweep_mj.experiments.pool import map_in_workers
from csweep_mj.record.house_recording import open_house_recording, recording_path
from csweep_mj.record.live import LiveView
from csweep_mj.sim.house_agents import make_house_agent
from csweep_mj.sim.house_env import HouseConfig, HouseWorld
from csweep_mj.sim.house_measures import GoalTally, run_fields
from csweep_mj.sim.house_model import CubicleDraws, ModelConfig
from csweep_mj.sim.scene import Scene, load_scene
from csweep_mj.sim.team_house import physics_world
from csweep_mj.sim.team_house_model import model_world

Pose = tuple[float, float, float]
"""A cubicle pose ``(x_m, y_m, yaw_rad)``."""

_SAME_POSE_M = 0.05
"""Two poses this close (and within ``_SAME_POSE_RAD``) are one pose (a pose seen in training)."""
_SAME_POSE_RAD = math.radians(1.0)


class FurnitureError(ValueError):
    """A furniture grid cannot run (no pose, agent or seed; a dps-max run without a policy)."""


@dataclass(frozen=True)
class HouseRun:
    """One run of the grid.

    Attributes:
        scene: the scene file.
        pose: the cubicle's pose, or None for the scene's own.
        agent: the agent's name.
        seed: the run seed (start cell, start yaw, the agent's randomness, drawn sources).
        duration_s: simulated seconds measured.
        warmup_s: simulated seconds run first, not measured.
        policy: the checkpoint (dps-max), or None.
        house: the house settings.
        record: the MCAP file to write, or None.
        command: the command line (recorded in the MCAP).
        world: ``"physics"`` (MuJoCo, the judge) or ``"model"`` (the fast house model,
            ``csweep_mj.sim.house_model``, the cubicle fixed at ``pose``).
        robots: robots sweeping together (beyond the paper; ``csweep_mj.sim.team_house``).
        team_channel: a team's observation channel of the other robots (``TeamHouseWorld``).
    """

    scene: str
    pose: Pose | None
    agent: str
    seed: int
    duration_s: float
    warmup_s: float = 0.0
    policy: str | None = None
    house: HouseConfig = field(default_factory=HouseConfig)
    record: str | None = None
    command: str = ""
    world: str = "physics"
    robots: int = 1
    team_channel: bool = False


WORLDS: tuple[str, ...] = ("physics", "model")
"""What a run drives in (``HouseRun.world``)."""


def agent_house(agent: str, house: HouseConfig) -> HouseConfig:
    """The house settings of ``agent``'s run: ``house`` for dps-max (its policy's), and for a
    baseline the same with the paper's action set, whatever the policy's ``wait_action``."""
    return house if agent == "dps-max" else replace(house, wait_action=True)


def make_house_world(
    kind: str,
    scene: Scene,
    house: HouseConfig,
    seed: int,
    robots: int = 1,
    team_channel: bool = False,
) -> HouseWorld:
    """The world of a run: ``"physics"`` (``HouseWorld``, or ``TeamHouseWorld`` for several
    ``robots``, the scene loaded with as many) or ``"model"`` (``HouseModelWorld``, or
    ``TeamHouseModelWorld`` for a team, with the cubicle where the scene has it); ``seed`` draws
    the sources of scenes without any.

    Raises:
        FurnitureError: an unknown kind.
    """
    if kind == "physics":
        return physics_world(scene, house, seed, robots, team_channel)
    if kind == "model":
        fixed = ModelConfig(cubicle=CubicleDraws(randomize=False))
        return model_world(scene, house, seed, fixed, robots, team_channel)
    raise FurnitureError(f"unknown world {kind!r} (choose {', '.join(WORLDS)})")


def run_house(run: HouseRun, live: LiveView | None = None) -> dict[str, Any]:
    """Runs ``run`` and returns its row: the run's settings and ``run_fields``.

    Args:
        run: the run.
        live: a live view that shows it (recorded to a scratch file when ``run.record`` is
            None), or None.
    """
    scene = load_scene(run.scene, cubicle_pose=run.pose, robots=run.robots)
    world = make_house_world(run.world, scene, run.house, run.seed, run.robots, run.team_channel)
    policy = None if run.policy is None else Path(run.policy)
    agent = GoalTally(make_house_agent(run.agent, world, seed=run.seed, policy=policy), world)
    with contextlib.ExitStack() as stack:
        record = recording_path(stack, run.record, needed=live is not None)
        if live is not None:
            live.restart_clock()
        if record is not None:
            world.observer = stack.enter_context(
                open_house_recording(
                    record,
                    scene,
                    scene_file=run.scene,
                    agent=run.agent,
                    policy=run.policy,
                    seed=run.seed,
                    command=run.command,
                    live=live,
                )
            )
        measure = evaluate(
            world, agent, seed=run.seed, steps_s=run.duration_s, warmup_s=run.warmup_s
        )
    return {
        "agent": run.agent,
        "world": run.world,
        "pose": None if run.pose is None else list(run.pose),
        "seed": run.seed,
        "recording": run.record,
        **run_fields(world, agent, measure),
    }


@dataclass(frozen=True)
class FurnitureGrid:
    """Every pose x agent x seed of one scene.

    Attributes:
        scene: the scene file.
        poses: the cubicle's poses.
        agents: agent names (the first draws the figure).
        seeds: run seeds.
        duration_s: simulated seconds measured per run.
        out_dir: where the outputs go.
        warmup_s: simulated seconds run first in each run, not measured.
        policy: the dps-max checkpoint (needed when ``agents`` has dps-max).
        house: the house settings (the cell size must be the policy's).
        record: record every run, not only the figure's.
        command: the command line.
        world: what every run drives in (``WORLDS``; physics by default).
        robots: robots sweeping together in every run (``HouseRun.robots``).
        team_channel: a team's observation channel of the other robots.
    """

    scene: str
    poses: tuple[Pose, ...]
    agents: tuple[str, ...]
    seeds: tuple[int, ...]
    duration_s: float
    out_dir: str
    warmup_s: float = 0.0
    policy: str | None = None
    house: HouseConfig = field(default_factory=HouseConfig)
    record: bool = False
    command: str = ""
    world: str = "physics"
    robots: int = 1
    team_channel: bool = False

    def __post_init__(self) -> None:
        for name in ("poses", "agents", "seeds"):
            if not getattr(self, name):
                raise FurnitureError(f"the grid needs at least one of its {name}")
        if "dps-max" in self.agents and self.policy is None:
            raise FurnitureError("agent dps-max needs --policy")
        if self.policy is not None and "dps-max" not in self.agents:
            raise FurnitureError("--policy is for agent dps-max, which --agents does not name")
        for name in ("poses", "agents", "seeds"):
            values = getattr(self, name)
            if len(set(values)) != len(values):
                raise FurnitureError(f"the grid's {name} repeat one another: {list(values)}")

    def trained_poses(self) -> list[Pose]:
        """The cubicle poses of the policy's training data (none without a policy, or for a
        policy trained in the house model, whose poses were drawn)."""
        if self.policy is None:
            return []
        details = load_policy(self.policy).metadata.world_details
        poses = details.get("data", {}).get("cubicle_poses", [])
        return [tuple(float(v) for v in pose) for pose in poses]  # type: ignore[misc]

    def seen_in_training(self) -> Callable[[Pose], bool]:
        """Whether the policy's training saw a pose: one of its data's poses (``trained_poses``)
        or, for a policy trained in the house model, a pose its draws did not exclude (the
        held-out evaluation and ``--exclude-poses`` poses are unseen; the others lay in the
        range the cubicle was drawn from)."""
        if self.policy is not None:
            details = load_policy(self.policy).metadata.world_details
            if "model" in details:
                draws = ModelConfig.from_dict(details["model"]).cubicle
                return lambda pose: not draws.excludes(pose)
        trained = self.trained_poses()
        return lambda pose: is_trained_pose(pose, trained)

    def runs(self) -> list[HouseRun]:
        """The grid's runs, pose-major, then agent, then seed."""
        out = Path(self.out_dir)
        runs = []
        for i, pose in enumerate(self.poses):
            for agent in self.agents:
                for seed in self.seeds:
                    figure = agent == self.agents[0] and seed == self.seeds[0]
                    record = self.record or figure
                    runs.append(
                        HouseRun(
                            scene=self.scene,
                            pose=pose,
                            agent=agent,
                            seed=seed,
                            duration_s=self.duration_s,
                            warmup_s=self.warmup_s,
                            policy=self.policy if agent == "dps-max" else None,
                            house=agent_house(agent, self.house),
                            record=str(out / "runs" / f"pose{i}_{agent}_seed{seed}.mcap")
                            if record
                            else None,
                            command=self.command,
                            world=self.world,
                            robots=self.robots,
                            team_channel=self.team_channel,
                        )
                    )
        return runs


def is_trained_pose(pose: Pose, trained: Sequence[Pose]) -> bool:
    """Whether ``pose`` is one of ``trained`` (within 5 cm and 1 degree)."""
    return any(
        math.hypot(pose[0] - t[0], pose[1] - t[1]) <= _SAME_POSE_M
        and abs(math.remainder(pose[2] - t[2], math.tau)) <= _SAME_POSE_RAD
        for t in trained
    )


def run_grid(
    grid: FurnitureGrid,
    workers: int,
    progress: Callable[[int, int], None] | None = None,
    live: LiveView | None = None,
) -> list[dict[str, Any]]:
    """Runs every run of ``grid`` on ``workers`` processes (1: in this process).

    Args:
        grid: the grid.
        workers: worker processes.
        progress: called with (runs done, runs in all) as runs finish.
        live: a live view: then the runs go one at a time in this process, each shown.

    Returns:
        One row per run (``run_house``), in ``grid.runs()``'s order.

    Raises:
        SceneError: a pose puts the cubicle where it does not fit (before any run).
    """
    for pose in grid.poses:  # every pose is checked before the first run and the first file
        load_scene(grid.scene, cubicle_pose=pose)
    (Path(grid.out_dir) / "runs").mkdir(parents=True, exist_ok=True)
    if live is not None:  # one run at a time, in this process, where the server is
        return map_in_workers(functools.partial(run_house, live=live), grid.runs(), 1, progress)
    return map_in_workers(run_house, grid.runs(), workers, progress)


# -- outputs ----------------------------------------------------------------------------------


def pose_label(pose: Pose) -> str:
    """``(x, y, yaw)`` in metres and degrees."""
    return f"({pose[0]:g}, {pose[1]:g}, {math.degrees(pose[2]):.0f} deg)"


def summarise(grid: FurnitureGrid, rows: Sequence[dict[str, Any]]) -> list[dict[str, Any]]:
    """One summary per pose x agent: medians over seeds of DPS, ADT, distance, failures and
    ``goals_near_cubicle``, and per source the mean detections."""
    seen = grid.seen_in_training()
    out = []
    for i, pose in enumerate(grid.poses):
        for agent in grid.agents:
            mine = [r for r in rows if r["agent"] == agent and _same(r["pose"], pose)]

            def median(key: str, rows_: list[dict[str, Any]] = mine) -> float | None:
                values = [r[key] for r in rows_ if r[key] is not None]
                return float(np.median(values)) if values else None

            names = [s["name"] for s in mine[0]["sources"]] if mine else []
            out.append(
                {
                    "pose_index": i,
                    "pose": list(pose),
                    "seen_in_training": seen(pose),
                    "agent": agent,
                    "seeds": [r["seed"] for r in mine],
                    "dps": median("dps"),
                    "adt": median("adt"),
                    "goals_near_cubicle": median("goals_near_cubicle"),
                    "distance_m": median("distance_m"),
                    "failures": median("failures"),
                    "detections_by_source": {
                        name: float(np.mean([r["sources"][k]["detections"] for r in mine]))
                        for k, name in enumerate(names)
                    },
                }
            )
    return out


def _same(row_pose: list[float] | None, pose: Pose) -> bool:
    return row_pose is not None and np.allclose(row_pose, pose)


def markdown_table(grid: FurnitureGrid, summary: Sequence[dict[str, Any]]) -> str:
    """The summary as a Markdown table (one row per pose x agent)."""
    names = list(summary[0]["detections_by_source"]) if summary else []
    head = [
        "pose",
        "seen",
        "agent",
        "DPS",
        "ADT (s)",
        *[f"det. {n}" for n in names],
        "goals near cubicle",
        "distance (m)",
        "failures",
    ]
    lines = [
        f"Scene `{Path(grid.scene).name}`"
        + (" in the house model (no physics)" if grid.world == "model" else "")
        + f", {grid.duration_s:g} s measured per run"
        f" after {grid.warmup_s:g} s of warm-up, seeds {', '.join(map(str, grid.seeds))};"
        " medians over seeds (detections: means).",
        "",
        "| " + " | ".join(head) + " |",
        "|" + "---|" * len(head),
    ]
    for s in summary:
        cells = [
            pose_label(tuple(s["pose"])),  # type: ignore[arg-type]
            "yes" if s["seen_in_training"] else "no",
            s["agent"],
            _fmt(s["dps"], 4),
            _fmt(s["adt"], 1),
            *[_fmt(s["detections_by_source"][n], 1) for n in names],
            _fmt(s["goals_near_cubicle"], 2),
            _fmt(s["distance_m"], 0),
            _fmt(s["failures"], 0),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _fmt(value: float | None, digits: int) -> str:
    return "-" if value is None else f"{value:.{digits}f}"


def figure4(grid: FurnitureGrid, rows: Sequence[dict[str, Any]], panel_px: int = 640) -> np.ndarray:
    """The paper's Figure 4 for the grid's poses: (H, W * poses, 3) uint8 RGB."""
    from csweep_mj.record.reader import read_recording
    from csweep_mj.record.render import OverlayStyle, RenderConfig, render_recording

    config = RenderConfig(
        width_px=panel_px, height_px=panel_px, style=OverlayStyle(path_rgb=(0, 0, 0))
    )
    seen_in_training = grid.seen_in_training()
    panels = []
    for pose in grid.poses:
        row = next(
            r
            for r in rows
            if r["agent"] == grid.agents[0]
            and r["seed"] == grid.seeds[0]
            and _same(r["pose"], pose)
        )
        seen = "seen in training" if seen_in_training(pose) else "not seen in training"
        title = f"{grid.agents[0]}, cubicle {pose_label(pose)}, {seen}"
        panels.append(
            render_recording(read_recording(row["recording"]), config=config, title=title)
        )
    return np.concatenate(panels, axis=1)


def write_outputs(grid: FurnitureGrid, rows: Sequence[dict[str, Any]]) -> dict[str, Path]:
    """Writes ``results.json``, ``results.md`` and ``figure4.png`` in ``grid.out_dir``
    (each atomically), then removes the run recordings an earlier grid left in ``runs/`` that
    this one did not make (``--force``); returns the outputs' paths by name."""
    import cv2

    out = Path(grid.out_dir)
    summary = summarise(grid, rows)
    document = {"grid": asdict(grid), "summary": summary, "runs": list(rows)}
    paths = {
        "results.json": out / "results.json",
        "results.md": out / "results.md",
        "figure4.png": out / "figure4.png",
    }
    text = json.dumps(document, indent=1, sort_keys=True, default=str)
    atomic_write(paths["results.json"], lambda f: f.write(text.encode()))
    table = markdown_table(grid, summary)
    atomic_write(paths["results.md"], lambda f: f.write(table.encode()))
    image = figure4(grid, rows)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(image[:, :, ::-1]))
    if not ok:
        raise FurnitureError("cannot encode figure4.png")
    atomic_write(paths["figure4.png"], lambda f: f.write(png.tobytes()))
    made = {Path(run.record).name for run in grid.runs() if run.record is not None}
    for earlier in (out / "runs").glob("pose*_seed*.mcap"):
        if earlier.name not in made:
            earlier.unlink()
    return paths
