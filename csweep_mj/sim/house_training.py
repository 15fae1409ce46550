"""DPS-max trained in the MuJoCo house from route data (the paper's section V-C).

``HouseWorldSpec`` is the house as a world factory (``csweep_mj.core.world.WorldFactory``): the
trainers build and rebuild it from plain values. ``replay_from_data`` turns a data file
(``csweep_mj.sim.house_data``) into a replay buffer, and ``train_house`` runs Deep R-learning
off-policy on it (``csweep_mj.agents.offline``), evaluating the greedy policy under physics with
the cubicle at each pose the data saw.

A policy trained online in the house model instead (``csweep_mj.sim.house_model``, by the
trainer of every world, ``csweep_mj.agents.trainer``) is checked under physics at the end by
``check_under_physics``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from csweep_mj.agents.offline import OfflineTrainer
from csweep_mj.agents.progress import Progress
from csweep_mj.agents.replay import REPLAY_DTYPES, ReplayBuffer
from csweep_mj.agents.trainer import RLearningConfig, TrainResult
from csweep_mj.sim.house_data import HouseData, file_sha256, load_transitions
from csweep_mj.sim.house_env import HouseConfig, HouseWorld
from csweep_mj.sim.scene import load_scene


@dataclass(frozen=True)
class HouseWorldSpec:
    """A house world from plain values (a ``WorldFactory``).

    Attributes:
        scene: the scene file.
        cubicle: the cubicle's pose ``(x_m, y_m, yaw_rad)``, or None for the file's.
        house: the house settings.
        event_instance: seed of drawn sources (scenes that declare none).
    """

    scene: str = ""
    cubicle: tuple[float, float, float] | None = None
    house: HouseConfig = field(default_factory=HouseConfig)
    event_instance: int = 0

    def make(self) -> HouseWorld:
        """A fresh world."""
        scene = load_scene(self.scene, cubicle_pose=self.cubicle)
        return HouseWorld(scene, self.house, event_instance=self.event_instance)

    def make_eval_worlds(self) -> list[HouseWorld]:
        """The world of the greedy evaluations: one like the training world."""
        return [self.make()]

    def details(self, world: HouseWorld) -> dict[str, Any]:
        """How the world was built, for the policy metadata."""
        extent = world.scene.floor_extent_m
        return {
            "scene": Path(self.scene).name,
            "scene_sha256": file_sha256(self.scene),
            "cubicle": None if self.cubicle is None else list(self.cubicle),
            "resolution_m": world.costmap.resolution_m,
            "floor_extent_m": [extent.x_min_m, extent.x_max_m, extent.y_min_m, extent.y_max_m],
            "alpha_per_s": world.config.alpha_per_s,
        }


def replay_from_data(
    data: HouseData,
    relabel_every_s: float = 0.0,
    replay_dtype: str = "float16",
    spare_transitions: int = 0,
    spare_states: int = 0,
    relabel_horizon_s: float = 0.0,
) -> ReplayBuffer:
    """The data's transitions (``load_transitions``) in a replay buffer holding all of them,
    with room for ``spare_transitions`` more (and their ``spare_states``) driven online."""
    t = load_transitions(data, relabel_every_s, REPLAY_DTYPES[replay_dtype], relabel_horizon_s)
    # The buffer's static part of a state is its (obstacle grid, action mask) pair.
    pairs, static_id = np.unique(
        np.column_stack([t.state_obstacles, t.state_mask]), axis=0, return_inverse=True
    )
    return ReplayBuffer.from_arrays(
        data.grid_shape,
        static_obstacles=t.obstacles[pairs[:, 0]],
        static_free=t.masks[pairs[:, 1]],
        static_id=static_id.reshape(-1),
        robot=t.state_robot,
        dynamic=t.dynamic(),
        obs_id=t.obs_id,
        next_id=t.next_id,
        action=t.action,
        reward=t.reward,
        detections=t.detections,
        duration_s=t.duration_s,
        spare_transitions=spare_transitions,
        spare_states=spare_states,
    )


def train_house(
    data: HouseData,
    config: RLearningConfig,
    policy_path: str | Path,
    *,
    relabel_every_s: float = 0.0,
    relabel_horizon_s: float = 0.0,
    online_steps: int = 0,
    conservative_weight: float = 0.0,
    online_explore: str = "free",
    command: str = "",
    progress: Progress | None = None,
    log_dir: str | Path | None = None,
) -> TrainResult:
    """Trains a house policy off-policy from ``data`` (``csweep_mj.agents.offline``).

    The greedy evaluations run in ``config.world``'s scene with the cubicle at each pose of the
    data (one evaluation world per pose), and their mean DPS picks the kept weights. With
    ``online_steps``, training then goes on driving epsilon-greedily under physics, the cubicle
    at the data's poses in turn (worlds of their own, built like the evaluation worlds).

    Args:
        data: the route data.
        config: the settings; ``config.world`` must be a ``HouseWorldSpec``.
        policy_path: the policy file to write.
        relabel_every_s: relabel a sighting of a drive every this many seconds (0: none).
        relabel_horizon_s: relabel every state up to this many seconds after a decision as an
            action from it (beyond the paper; 0: none; ``load_transitions``).
        online_steps: steps of online continuation after the offline phase (0: none).
        conservative_weight: the weight of CQL's penalty (beyond the paper; 0: none, see
            ``csweep_mj.agents.offline``).
        online_explore: "free" (random online actions and starts among every free cell,
            Algorithm 1's) or "data" (among the cells the data chose; beyond the paper).
        command: the exact command line.
        progress: where progress goes, or None.
        log_dir: TensorBoard's folder (None: none; the curve CSV is written beside the policy).
    """
    spec = config.world
    poses = [tuple(float(v) for v in p) for p in data.meta["cubicle_poses"]] or [spec.cubicle]
    specs = [HouseWorldSpec(spec.scene, pose, spec.house, spec.event_instance) for pose in poses]
    eval_worlds = [s.make() for s in specs]
    online_worlds = [s.make() for s in specs] if online_steps else []
    resets = online_steps // config.decisions_per_reset + 1
    buffer = replay_from_data(
        data,
        relabel_every_s,
        config.replay_dtype,
        online_steps,
        online_steps + resets,
        relabel_horizon_s,
    )
    details = {
        "file": data.path.name,
        "route": Path(data.meta["route"]).name,
        "cubicle_poses": data.meta["cubicle_poses"],
        "duration_s": data.meta["duration_s"],
        "relabel_every_s": relabel_every_s,
        "relabel_horizon_s": relabel_horizon_s,
        "online_steps": online_steps,
        "online_explore": online_explore,
        "decisions": int(np.count_nonzero(data.arrays["decision_action"] >= 0)),
    }
    return OfflineTrainer(
        config,
        buffer,
        eval_worlds,
        policy_path,
        data_sha256=file_sha256(data.path),
        data_details=details,
        command=command,
        progress=progress,
        log_dir=log_dir,
        online_worlds=online_worlds,
        online_steps=online_steps,
        conservative_weight=conservative_weight,
        online_explore=online_explore,
    ).run()


@dataclass(frozen=True)
class PhysicsCheck:
    """The kept weights of a model training, run under physics at one cubicle pose.

    Attributes:
        pose: the cubicle's pose ``(x_m, y_m, yaw_rad)``.
        dps: detections per second of the run.
        detections: each source's detections, by name.
        decisions: decisions of the run.
        distance_m: distance driven.
    """

    pose: tuple[float, float, float]
    dps: float
    detections: dict[str, int]
    decisions: int
    distance_m: float


def check_under_physics(
    policy_path: str | Path, spec: Any, duration_s: float, seed: int = 0
) -> list[PhysicsCheck]:
    """Runs a policy trained in the house model (``spec``, a ``HouseModelSpec``) under physics
    at each of its evaluation poses (with the spec's sources: a scene's own, or those its
    ``event_instance`` draws), for ``duration_s`` from ``seed``'s start, and writes the
    results into the policy's metadata (``world_details["physics_check"]``). A team's policy
    runs with its team under physics (``TeamHouseWorld``), every robot deciding with it.

    Returns:
        One result per evaluation pose.
    """
    from dataclasses import asdict, replace

    from csweep_mj.agents.checkpoint import load_policy, save_policy
    from csweep_mj.agents.dps_max import DpsMaxAgent
    from csweep_mj.core.evaluation import evaluate
    from csweep_mj.sim.house_measures import source_results

    policy = load_policy(policy_path)
    checks = []
    for pose in spec.eval_poses:
        world = spec.physics_world(pose)
        measure = evaluate(
            world, DpsMaxAgent.from_policy(world, policy), seed=seed, steps_s=duration_s
        )
        checks.append(
            PhysicsCheck(
                pose=tuple(float(v) for v in pose),
                dps=measure.dps,
                detections={s["name"]: s["detections"] for s in source_results(world)},
                decisions=measure.decisions,
                distance_m=float(world.distance_m),
            )
        )
    details = {**policy.metadata.world_details, "physics_check": [asdict(c) for c in checks]}
    save_policy(policy_path, policy.params, replace(policy.metadata, world_details=details))
    return checks
