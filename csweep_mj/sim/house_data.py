"""Off-policy data from a human-like route in the house, and the SMDP transitions it holds.

``collect`` drives a route (``csweep_mj.sim.routes``) under physics for ``duration_s`` simulated
seconds, moving the cubicle through the given poses on a schedule: the run is split into
*segments* of ``move_every_s``; segment ``i`` has the cubicle at pose ``i mod len(poses)`` and
starts a fresh world run (``reset``: no pending events, nothing seen) with the robot on a
waypoint. So the robot sees the cubicle from many places, as in the paper's section V-C.

What is stored is the run's log, not its observations: every observation of a house run is a
function of the costmap, the robot's cell, the time and the times each cell was last seen, and
those are rebuilt exactly from the sightings (``info["sight_cells"]``, ``info["sight_times_s"]``:
where the robot's 2 m disc was centred each second). A file of hours of driving is a few
megabytes, and any second of a drive can be turned into a state.

Data file (``numpy.savez_compressed``, written atomically), arrays:

* ``format`` = ``"csweep_mj.house-transitions"``, ``version`` = 1.
* ``meta``: one JSON object: scene file and its SHA-256, the world identity (map hash, grid
  shape, channels, alpha), costmap resolution and origin, detection radius, route file, cubicle
  poses, seed, durations, the house options and the command line.
* ``obstacles`` (G, H, W) uint8: the distinct costmap grids (one per cubicle pose).
* ``furniture`` (G, H, W) uint8, only where the house had ``furniture_channel`` on (beyond the
  paper): the cubicle's cells beside each obstacle grid, the observation's fourth channel.
* ``masks`` (M, ceil(H*W/8)) uint8: the distinct action masks, ``numpy.packbits``.
* Segments (R,): ``segment_obstacles`` int32 (index into ``obstacles``), ``segment_cubicle``
  (R, 3) float64 (x_m, y_m, yaw_rad).
* Decisions (D,), the states at the end of each decision, a segment's reset state first:
  ``decision_segment`` int32, ``decision_n`` int32 (decisions taken in the segment: 0 at reset),
  ``decision_t_s`` float64 (seconds since the segment's reset), ``decision_robot_cell`` int64,
  ``decision_action`` int64 (the goal that led here; -1 at reset), ``decision_mask`` int32
  (index into ``masks``: the valid goals from here), ``decision_detections_total`` int64
  (``phi_n``).
* Sightings (S,): ``sight_segment`` int32, ``sight_cell`` int64, ``sight_t_s`` float64.
* Detections (E,): ``detection_segment`` int32, ``detection_t_s`` float64 (when each event was
  seen).

``load_transitions`` turns a file into SMDP transitions ``(s, a, r, d, tau, s')``:

* the real ones: decision ``n`` to ``n + 1`` of each segment, ``a`` the goal driven to (the
  robot's own cell for a one-second wait, a route's ``pause_s``);
* with ``relabel_every_s > 0`` (beyond the paper, which trains on the route's own decisions), also
  each ``relabel_every_s``-th sighting along a drive, relabelled as if its cell had been the goal:
  ``s`` the drive's start, ``a`` the sighted cell, ``s'`` the state at that second, ``d`` the
  detections up to it. A drive passes many free cells whose outcome is observed; the path to such
  a cell is the start of the drive's path, so the relabelled transition is one the robot could
  have taken. Its reward uses decision count ``n + 1``, as if the drive had ended there;
* with ``relabel_horizon_s > 0`` (beyond the paper, hindsight relabelling over several
  decisions), also from each decision's state to every later state of its segment (the next
  decisions' and the relabelled sightings') up to ``relabel_horizon_s`` later, one transition per
  cell, the earliest: ``a`` the cell the robot was on, ``d`` the detections and ``tau`` the
  seconds in between, the reward again with count ``n + 1``. The route's path there (stops
  included) is one the robot could have driven, though not the planner's shortest, so ``tau``
  is an upper bound on the goal's own duration. A route's decisions supervise one cell of a
  state each; this gives a state the outcomes of every cell the route reached soon after. The
  robot's own cell is left out (going there is a one-second wait).

Rewards: ``telescoping`` (the paper's ``(n+1) phi_{n+1} / t_{n+1} - n phi_n / t_n``, 0 for the
first decision of a segment) is stored as ``r``; ``d`` and ``tau`` serve the ``smdp-rate`` mode.
"""

from __future__ import annotations

import hashlib
import json
import math
from collections.abc import Callable, Sequence
from dataclasses import asdict, dataclass
from itertools import pairwise
from pathlib import Path
from typing import Any

import numpy as np

from csweep_mj.agents.checkpoint import world_identity
from csweep_mj.core.files import atomic_write
from csweep_mj.core.sweep_env import uncertainty_channel
from csweep_mj.core.world import (
    OBSTACLE_CHANNEL,
    ROBOT_CHANNEL,
    UNCERTAINTY_CHANNEL,
    telescoping_reward,
)
from csweep_mj.sim.house_env import (
    FURNITURE_CHANNEL,
    HouseConfig,
    HouseError,
    HouseWorld,
    RunObserver,
    mark_seen,
    sight_disk,
)
from csweep_mj.sim.routes import Route, RouteAgent, check_route_inside
from csweep_mj.sim.scene import Pose2D, Scene, reset_scene

DATA_FORMAT = "csweep_mj.house-transitions"
DATA_VERSION = 1
_SEGMENT_SEED_STREAM = 0xC011


class HouseDataError(ValueError):
    """A data file that cannot be read, or a collection that cannot run."""


@dataclass(frozen=True)
class CollectSummary:
    """What a collection did.

    Attributes:
        segments: world runs (one per cubicle placement).
        decisions: route decisions taken.
        sightings: once-a-second sightings logged.
        detections: events detected.
        sim_time_s: simulated seconds driven.
        distance_m: metres driven.
        failures: drives that stalled or timed out.
    """

    segments: int
    decisions: int
    sightings: int
    detections: int
    sim_time_s: float
    distance_m: float
    failures: int


class _DetectionLog:
    """A run observer that notes when events are detected (the house tells observers), and
    passes every call on to ``then`` (a recording), if any."""

    def __init__(self, then: RunObserver | None = None) -> None:
        self.times_s: list[float] = []
        self.then = then

    def on_reset(self, world: HouseWorld) -> None:
        """Passes it on."""
        if self.then is not None:
            self.then.on_reset(world)

    def on_tick(self, t_s: float, pose: tuple[float, float, float]) -> None:
        """Passes it on."""
        if self.then is not None:
            self.then.on_tick(t_s, pose)

    def on_decision(self, t_s: float, goal_cell: int, goal_xy_m: Any, plan_xy_m: Any) -> None:
        """Passes it on."""
        if self.then is not None:
            self.then.on_decision(t_s, goal_cell, goal_xy_m, plan_xy_m)

    def on_detection(self, t_s: float, source: int, occurred_s: float) -> None:
        """Notes the detection's time."""
        self.times_s.append(float(t_s))
        if self.then is not None:
            self.then.on_detection(t_s, source, occurred_s)

    def on_step(self, world: HouseWorld, info: dict[str, Any]) -> None:
        """Passes it on."""
        if self.then is not None:
            self.then.on_step(world, info)


class _Log:
    """The arrays of a data file, as they grow."""

    def __init__(self) -> None:
        self.obstacles: list[np.ndarray] = []
        self.furniture: list[np.ndarray] = []
        self.masks: list[np.ndarray] = []
        self._mask_ids: dict[bytes, int] = {}
        self.segment_obstacles: list[int] = []
        self.segment_cubicle: list[tuple[float, float, float]] = []
        self.decisions: dict[str, list[Any]] = {
            k: [] for k in ("segment", "n", "t_s", "robot_cell", "action", "mask", "total")
        }
        self.sights: dict[str, list[Any]] = {"segment": [], "cell": [], "t_s": []}
        self.detections: dict[str, list[Any]] = {"segment": [], "t_s": []}

    def begin_segment(
        self, grid: np.ndarray, furniture: np.ndarray | None, cubicle: tuple[float, float, float]
    ) -> int:
        key = grid.astype(np.uint8)
        same = [
            i
            for i, known in enumerate(self.obstacles)
            if np.array_equal(known, key)
            and (furniture is None or np.array_equal(self.furniture[i], furniture))
        ]
        if not same:
            same = [len(self.obstacles)]
            self.obstacles.append(key)
            if furniture is not None:
                self.furniture.append(furniture.astype(np.uint8))
        self.segment_obstacles.append(same[0])
        self.segment_cubicle.append(cubicle)
        return len(self.segment_obstacles) - 1

    def _mask_id(self, mask: np.ndarray) -> int:
        packed = np.packbits(np.asarray(mask, dtype=bool))
        key = packed.tobytes()
        if key not in self._mask_ids:
            self._mask_ids[key] = len(self.masks)
            self.masks.append(packed)
        return self._mask_ids[key]

    def add(self, segment: int, n: int, action: int, info: dict[str, Any]) -> None:
        d = self.decisions
        d["segment"].append(segment)
        d["n"].append(n)
        d["t_s"].append(float(info["time_s"]))
        d["robot_cell"].append(int(info["robot_cell"]))
        d["action"].append(action)
        d["mask"].append(self._mask_id(info["action_mask"]))
        d["total"].append(int(info["detections_total"]))
        self.sights["segment"].extend([segment] * len(info["sight_cells"]))
        self.sights["cell"].extend(np.asarray(info["sight_cells"]).tolist())
        self.sights["t_s"].extend(np.asarray(info["sight_times_s"]).tolist())

    def add_detections(self, segment: int, times_s: Sequence[float]) -> None:
        self.detections["segment"].extend([segment] * len(times_s))
        self.detections["t_s"].extend(times_s)

    def arrays(self, meta: dict[str, Any]) -> dict[str, np.ndarray]:
        d, s, e = self.decisions, self.sights, self.detections
        furniture = {"furniture": np.stack(self.furniture)} if self.furniture else {}
        return {
            **furniture,
            "format": np.array(DATA_FORMAT),
            "version": np.array(DATA_VERSION),
            "meta": np.array(json.dumps(meta, sort_keys=True)),
            "obstacles": np.stack(self.obstacles),
            "masks": np.stack(self.masks),
            "segment_obstacles": np.array(self.segment_obstacles, np.int32),
            "segment_cubicle": np.array(self.segment_cubicle, np.float64).reshape(-1, 3),
            "decision_segment": np.array(d["segment"], np.int32),
            "decision_n": np.array(d["n"], np.int32),
            "decision_t_s": np.array(d["t_s"], np.float64),
            "decision_robot_cell": np.array(d["robot_cell"], np.int64),
            "decision_action": np.array(d["action"], np.int64),
            "decision_mask": np.array(d["mask"], np.int32),
            "decision_detections_total": np.array(d["total"], np.int64),
            "sight_segment": np.array(s["segment"], np.int32),
            "sight_cell": np.array(s["cell"], np.int64),
            "sight_t_s": np.array(s["t_s"], np.float64),
            "detection_segment": np.array(e["segment"], np.int32),
            "detection_t_s": np.array(e["t_s"], np.float64),
        }


def file_sha256(path: str | Path) -> str:
    """SHA-256 of a file's bytes."""
    return hashlib.sha256(Path(path).read_bytes()).hexdigest()


def collect(
    scene: Scene,
    route: Route,
    cubicle_poses: Sequence[Pose2D | tuple[float, float, float]],
    *,
    duration_s: float,
    seed: int,
    out: str | Path,
    move_every_s: float = 600.0,
    config: HouseConfig | None = None,
    command: str = "",
    progress: Callable[[float], None] | None = None,
    observer: RunObserver | None = None,
) -> CollectSummary:
    """Drives ``route`` in ``scene`` and writes the log as a data file (module docstring).

    Args:
        scene: the loaded scene (the world takes it over; its cubicle is moved).
        route: the route to drive.
        cubicle_poses: the cubicle's poses, visited in order, one per segment, cyclically
            (none: the cubicle, if any, stays where the scene has it).
        duration_s: simulated seconds in all.
        seed: seed of the segments' runs (start yaw, drawn sources).
        out: the data file to write (``.npz``).
        move_every_s: simulated seconds of a segment.
        config: house settings (fresh defaults when None).
        command: the command line, recorded in the file.
        progress: called with the simulated seconds done after each segment.
        observer: another observer of the drive (a recording: ``csweep house collect
            --record``), told of every segment in turn.

    Raises:
        HouseDataError: nothing to drive (no pose, a non-positive duration), or the scene has no
            cubicle to move.
        RouteError: a waypoint off the floor, or none reachable.
    """
    if not (math.isfinite(duration_s) and duration_s > 0):
        raise HouseDataError(f"duration must be positive, got {duration_s}")
    if not (math.isfinite(move_every_s) and move_every_s > 0):
        raise HouseDataError(f"segment length must be positive, got {move_every_s}")
    if cubicle_poses and scene.cubicle_body_id is None:
        raise HouseDataError(f"{scene.path.name} has no cubicle to move")
    extent = scene.floor_extent_m
    check_route_inside(route, extent.contains, extent.describe())
    out = Path(out)
    world = HouseWorld(scene, config, event_instance=seed)
    poses = [Pose2D(*(float(v) for v in p)) for p in cubicle_poses]
    for pose in poses:  # every pose must fit before hours of driving start
        _move_cubicle(world, pose)
    detections = _DetectionLog(observer)
    world.observer = detections
    log = _Log()
    done_s, decisions, distance_m, failures = 0.0, 0, 0.0, 0
    segment = 0
    while done_s < duration_s - 1e-9:
        pose = poses[segment % len(poses)] if poses else None
        if pose is not None:
            _move_cubicle(world, pose)
        length_s = min(move_every_s, duration_s - done_s)
        agent, obs, info = _start_segment(world, route, seed, segment, length_s)
        index = log.begin_segment(
            world.costmap.grid, world.furniture_grid, (math.nan,) * 3 if pose is None else pose
        )
        detections.times_s.clear()
        log.add(index, 0, -1, info)
        truncated, n = False, 0
        while not truncated:
            action = agent.act(obs, info)
            obs, _, _, truncated, info = world.step(action)
            n += 1
            log.add(index, n, action, info)
        log.add_detections(index, [t for t in detections.times_s if t > 0])
        decisions += n
        distance_m += world.distance_m
        failures += world.failures
        done_s += world.time_s
        segment += 1
        if progress is not None:
            progress(done_s)
    identity = world_identity_dict(world)
    meta = {
        "scene": str(scene.path),
        "scene_sha256": file_sha256(scene.path),
        "world": identity,
        "resolution_m": world.costmap.resolution_m,
        "origin_xy_m": list(world.costmap.origin_xy_m),
        "detection_radius_m": world.config.detection_radius_m,
        "route": str(route.path),
        "cubicle_poses": [list(map(float, p)) for p in cubicle_poses],
        "seed": seed,
        "duration_s": duration_s,
        "move_every_s": move_every_s,
        "house_config": _config_dict(world.config),
        "command": command,
    }
    write_data(out, log.arrays(meta))
    return CollectSummary(
        segments=segment,
        decisions=decisions,
        sightings=len(log.sights["cell"]),
        detections=len(log.detections["t_s"]),
        sim_time_s=done_s,
        distance_m=distance_m,
        failures=failures,
    )


def _move_cubicle(world: HouseWorld, pose: Pose2D) -> None:
    """Moves the cubicle with the robot back at the scene's start (clear of every pose the
    scene's start allows), so that a pose is refused only for what it overlaps itself."""
    reset_scene(world.scene)
    world.move_cubicle(pose)


def _start_segment(
    world: HouseWorld, route: Route, seed: int, segment: int, length_s: float
) -> tuple[RouteAgent, np.ndarray, dict[str, Any]]:
    """Resets the world on a waypoint that is free at this cubicle pose; the route's agent."""
    n = len(route.waypoints_m)
    first = (segment * 3) % n
    stream = np.random.SeedSequence([seed, _SEGMENT_SEED_STREAM, segment])
    start_seed = int(stream.generate_state(1)[0])
    goal_mask = world.goal_mask()
    for k in range(n):
        i = (first + k) % n
        x_m, y_m = (float(v) for v in route.waypoints_m[i])
        if goal_mask[world.cell_of(x_m, y_m)]:
            obs, info = world.reset(
                seed=start_seed, options={"start_xy_m": (x_m, y_m), "time_limit_s": length_s}
            )
            return RouteAgent(world, route, start_index=i + 1), obs, info
    raise HouseDataError(f"no waypoint of {route.path} is free with the cubicle where it is")


def world_identity_dict(world: HouseWorld) -> dict[str, Any]:
    """The world's identity (what a policy must fit) as JSON-ready values."""
    return asdict(world_identity(world))


def _config_dict(config: HouseConfig) -> dict[str, Any]:
    return json.loads(json.dumps(asdict(config), default=str))


def write_data(out: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Writes a data file atomically (a temporary file beside ``out``, then a rename)."""
    atomic_write(out, lambda handle: np.savez_compressed(handle, **arrays))


# -- reading --------------------------------------------------------------------------------------


@dataclass(frozen=True)
class HouseData:
    """A data file's log (the arrays of the module docstring) and its metadata.

    Attributes:
        path: the file.
        meta: the metadata object.
        arrays: every array by name.
    """

    path: Path
    meta: dict[str, Any]
    arrays: dict[str, np.ndarray]

    @property
    def grid_shape(self) -> tuple[int, int]:
        """(H, W) of the costmap."""
        return tuple(int(v) for v in self.arrays["obstacles"].shape[1:])  # type: ignore[return-value]

    @property
    def alpha_per_s(self) -> float:
        """The uncertainty rate the states are built with."""
        return float(self.meta["world"]["alpha_per_s"])

    @property
    def house_config(self) -> HouseConfig:
        """The house settings the data was collected with (cell size, noise, ...).

        Raises:
            HouseDataError: the metadata holds no valid settings.
        """
        try:
            return HouseConfig.from_dict(self.meta["house_config"])
        except (KeyError, HouseError) as error:
            raise HouseDataError(f"{self.path} holds no valid house settings ({error})") from None


_REQUIRED = (
    "obstacles",
    "masks",
    "segment_obstacles",
    "segment_cubicle",
    "decision_segment",
    "decision_n",
    "decision_t_s",
    "decision_robot_cell",
    "decision_action",
    "decision_mask",
    "decision_detections_total",
    "sight_segment",
    "sight_cell",
    "sight_t_s",
    "detection_segment",
    "detection_t_s",
)


def read_data(path: str | Path) -> HouseData:
    """Reads a data file.

    Raises:
        HouseDataError: the file is missing, unreadable, of another format, or inconsistent.
    """
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {k: npz[k] for k in npz.files}
    except FileNotFoundError:
        raise HouseDataError(f"data file {path} does not exist") from None
    except Exception as exc:  # numpy raises many types for a damaged archive
        raise HouseDataError(f"data file {path} cannot be read ({type(exc).__name__})") from None
    if str(arrays.get("format", "")) != DATA_FORMAT:
        raise HouseDataError(f"{path} is not a house data file")
    if int(arrays.get("version", -1)) != DATA_VERSION:
        raise HouseDataError(
            f"{path} has data version {arrays.get('version')}, this csweep_mj reads {DATA_VERSION}"
        )
    missing = [k for k in _REQUIRED if k not in arrays]
    if missing:
        raise HouseDataError(f"{path} lacks {', '.join(missing)}")
    try:
        meta = json.loads(str(arrays["meta"]))
    except (KeyError, json.JSONDecodeError):
        raise HouseDataError(f"{path} has no readable metadata") from None
    data = HouseData(path=path, meta=meta, arrays=arrays)
    _check_consistent(data)
    return data


def _check_consistent(data: HouseData) -> None:
    a = data.arrays
    n_cells = data.grid_shape[0] * data.grid_shape[1]
    problems = []
    if not np.all((a["decision_robot_cell"] >= 0) & (a["decision_robot_cell"] < n_cells)):
        problems.append("a robot cell off the grid")
    if not np.all((a["sight_cell"] >= 0) & (a["sight_cell"] < n_cells)):
        problems.append("a sighting off the grid")
    if not np.all((a["decision_mask"] >= 0) & (a["decision_mask"] < len(a["masks"]))):
        problems.append("an unknown action mask")
    if not np.all((a["segment_obstacles"] >= 0) & (a["segment_obstacles"] < len(a["obstacles"]))):
        problems.append("an unknown obstacle grid")
    if "furniture" in a and a["furniture"].shape != a["obstacles"].shape:
        problems.append("furniture grids that do not match the obstacle grids")
    channels = data.meta.get("world", {}).get("channels")
    if ("furniture" in a) != (channels == FURNITURE_CHANNEL + 1):
        problems.append("a furniture channel that the metadata's channel count does not name")
    segments = len(a["segment_obstacles"])
    for name in ("decision_segment", "sight_segment", "detection_segment"):
        if not np.all((a[name] >= 0) & (a[name] < segments)):
            problems.append(f"{name} names an unknown segment")
    problems += _timeline_problems(a)
    if problems:
        raise HouseDataError(f"{data.path} is inconsistent: {'; '.join(problems)}")


def _timeline_problems(a: dict[str, np.ndarray]) -> list[str]:
    """What breaks the data's timelines: every time finite and >= 0, each kind of record in
    segment order, decision times strictly increasing within a segment (sightings and
    detections never going back), detection counts >= 0 that never fall."""
    problems = []
    for kind in ("decision", "sight", "detection"):
        segment, t_s = a[f"{kind}_segment"], a[f"{kind}_t_s"]
        if segment.shape != t_s.shape or segment.ndim != 1:
            problems.append(f"{kind} segments and times of different lengths")
            continue
        if not np.all(np.isfinite(t_s) & (t_s >= 0)):
            problems.append(f"a {kind} time that is negative, NaN or infinite")
        if np.any(np.diff(segment) < 0):
            problems.append(f"{kind}s out of segment order")
        same = segment[1:] == segment[:-1]
        step_s = np.diff(t_s)[same]
        if np.any(step_s <= 0 if kind == "decision" else step_s < 0):
            problems.append(f"{kind} times that go backwards within a segment")
        if kind == "decision":
            counts = a["decision_detections_total"]
            if counts.shape != t_s.shape:
                problems.append("detection counts not one per decision")
            elif np.any(counts < 0) or np.any(np.diff(counts)[same] < 0):
                problems.append("detection counts that are negative or fall")
    return problems


@dataclass(frozen=True)
class Transitions:
    """SMDP transitions over a set of states (the states as compact parts).

    Attributes:
        obstacles: (G, H*W) float32 distinct obstacle grids.
        furniture: (G, H*W) float32 the cubicle's cells beside each (the furniture channel), or
            None when the data has no such channel.
        masks: (M, H*W) bool distinct action masks.
        state_obstacles: (N,) int32 each state's obstacle grid.
        state_mask: (N,) int32 each state's action mask.
        state_robot: (N,) int64 each state's robot cell.
        state_uncertainty: (N, H*W) the uncertainty channel of each state (float16 or float32).
        obs_id, next_id: (T,) int64 each transition's state and next state.
        action: (T,) int64.
        reward: (T,) float32 telescoping reward.
        detections: (T,) float32.
        duration_s: (T,) float32.
        relabelled: (T,) bool the transition is a relabelled one.
    """

    obstacles: np.ndarray
    furniture: np.ndarray | None
    masks: np.ndarray
    state_obstacles: np.ndarray
    state_mask: np.ndarray
    state_robot: np.ndarray
    state_uncertainty: np.ndarray
    obs_id: np.ndarray
    next_id: np.ndarray
    action: np.ndarray
    reward: np.ndarray
    detections: np.ndarray
    duration_s: np.ndarray
    relabelled: np.ndarray

    @property
    def channels(self) -> int:
        """Observation channels: 3, or 4 with the furniture channel."""
        return 3 if self.furniture is None else FURNITURE_CHANNEL + 1

    def dynamic(self) -> np.ndarray:
        """(N, C - 2, H*W) each state's channels after the robot's (a replay buffer's part)."""
        unc = self.state_uncertainty[:, None, :]
        if self.furniture is None:
            return unc
        furniture = self.furniture[self.state_obstacles].astype(unc.dtype)[:, None, :]
        return np.concatenate([unc, furniture], axis=1)

    def observation(self, state: int) -> np.ndarray:
        """The (C, H, W) float32 observation of state ``state``."""
        n_cells = self.obstacles.shape[1]
        obs = np.zeros((self.channels, n_cells), np.float32)
        obs[OBSTACLE_CHANNEL] = self.obstacles[self.state_obstacles[state]]
        obs[ROBOT_CHANNEL, self.state_robot[state]] = 1.0
        obs[UNCERTAINTY_CHANNEL] = self.state_uncertainty[state]
        if self.furniture is not None:
            obs[FURNITURE_CHANNEL] = self.furniture[self.state_obstacles[state]]
        return obs


def _horizon_edges(
    timeline: Sequence[tuple[int, float, int, int]],
    decided: Sequence[tuple[int, int, int]],
    masks: np.ndarray,
    horizon_s: float,
) -> list[tuple[int, int, int, float, int, float]]:
    """One segment's hindsight transitions (module docstring): from each decision's state to
    the earliest later state on each cell, up to ``horizon_s`` later, past the states its own
    next decision already reaches.

    Args:
        timeline: the segment's states in time order, (state, t_s, robot cell, detections).
        decided: its decisions in time order, (index into ``timeline``, n, mask index).
        masks: (M, H*W) bool the action masks.
        horizon_s: how far ahead.

    Returns:
        (state, next state, action cell, telescoping reward, detections, duration_s) tuples.
    """
    edges = []
    for (at, n, mask_id), (reached, _, _) in pairwise(decided):
        state, t_s, _, total = timeline[at]
        # the next decision's state, and the sightings relabelled on its drive, are edges already
        cells = {cell for _, _, cell, _ in timeline[at : reached + 1]}
        for later in range(reached + 1, len(timeline)):
            target, t_later, cell, phi = timeline[later]
            if t_later - t_s > horizon_s + 1e-9:
                break
            if cell in cells or not masks[mask_id, cell]:
                continue
            cells.add(cell)
            reward = telescoping_reward(n + 1, phi, t_later, total, t_s)
            edges.append((state, target, cell, reward, phi - total, t_later - t_s))
    return edges


def load_transitions(
    data: HouseData,
    relabel_every_s: float = 0.0,
    dtype: type = np.float16,
    relabel_horizon_s: float = 0.0,
) -> Transitions:
    """The data's SMDP transitions (module docstring), their states rebuilt from the sightings.

    Args:
        data: a read data file.
        relabel_every_s: also relabel a drive's sighting every this many seconds as an action
            (0: the route's own decisions only).
        dtype: storage type of the uncertainty channel.
        relabel_horizon_s: also relabel every later state up to this many seconds after a
            decision as an action from it (0: off).
    """
    for name, value in (("interval", relabel_every_s), ("horizon", relabel_horizon_s)):
        if not (math.isfinite(value) and value >= 0):
            raise HouseDataError(f"relabel {name} must be >= 0 s, got {value}")
    a = data.arrays
    height, width = data.grid_shape
    n_cells = height * width
    alpha = data.alpha_per_s
    disk = sight_disk(data.meta["detection_radius_m"] / data.meta["resolution_m"])
    masks = np.unpackbits(a["masks"], axis=1, count=n_cells).astype(bool)
    states: dict[str, list[Any]] = {"obstacles": [], "mask": [], "robot": [], "unc": []}
    edges: dict[str, list[Any]] = {k: [] for k in ("s", "n", "a", "r", "d", "tau", "relabel")}

    def add_state(obstacle_id: int, mask_id: int, robot: int, last_seen: np.ndarray, t: float):
        states["obstacles"].append(obstacle_id)
        states["mask"].append(mask_id)
        states["robot"].append(robot)
        states["unc"].append(uncertainty_channel(last_seen, t, alpha).ravel().astype(dtype))
        return len(states["robot"]) - 1

    def add_edge(s: int, n: int, action: int, reward: float, det: int, tau: float, rel: bool):
        for key, value in zip(edges, (s, n, action, reward, det, tau, rel), strict=True):
            edges[key].append(value)

    for segment in range(len(a["segment_obstacles"])):
        obstacle_id = int(a["segment_obstacles"][segment])
        rows = np.flatnonzero(a["decision_segment"] == segment)
        sights = np.flatnonzero(a["sight_segment"] == segment)
        sight_t = a["sight_t_s"][sights]
        sight_cell = a["sight_cell"][sights]
        det_t = np.sort(a["detection_t_s"][a["detection_segment"] == segment])
        last_seen = np.full((height, width), -np.inf)
        next_sight = 0
        prev_state = -1
        # this segment's states in time order, (state, t_s, robot cell, detections so far), and
        # its decisions, (index into timeline, n, mask), for the horizon's relabelling
        timeline: list[tuple[int, float, int, int]] = []
        decided: list[tuple[int, int, int]] = []
        for row in rows.tolist():
            t_end = float(a["decision_t_s"][row])
            n = int(a["decision_n"][row])
            mask_id = int(a["decision_mask"][row])
            total = int(a["decision_detections_total"][row])
            start_t = float(a["decision_t_s"][row - 1]) if n > 0 else 0.0
            start_total = int(a["decision_detections_total"][row - 1]) if n > 0 else 0
            last_relabel = start_t
            while next_sight < len(sights) and sight_t[next_sight] <= t_end + 1e-9:
                t_k, cell_k = float(sight_t[next_sight]), int(sight_cell[next_sight])
                mark_seen(last_seen, cell_k, t_k, disk)
                next_sight += 1
                due = relabel_every_s > 0 and t_k - last_relabel >= relabel_every_s - 1e-9
                if n > 0 and due and t_k < t_end - 1e-9 and masks[mask_id, cell_k]:
                    det = int(
                        np.searchsorted(det_t, t_k, "right")
                        - np.searchsorted(det_t, start_t, "right")
                    )
                    phi = start_total + det
                    reward = telescoping_reward(n, phi, t_k, start_total, start_t)
                    state = add_state(obstacle_id, mask_id, cell_k, last_seen, t_k)
                    add_edge(prev_state, state, cell_k, reward, det, t_k - start_t, True)
                    timeline.append((state, t_k, cell_k, phi))
                    last_relabel = t_k
            robot = int(a["decision_robot_cell"][row])
            state = add_state(obstacle_id, mask_id, robot, last_seen, t_end)
            decided.append((len(timeline), n, mask_id))
            timeline.append((state, t_end, robot, total))
            if n > 0:
                reward = telescoping_reward(n, total, t_end, start_total, start_t)
                add_edge(
                    prev_state,
                    state,
                    int(a["decision_action"][row]),
                    reward,
                    total - start_total,
                    t_end - start_t,
                    False,
                )
            prev_state = state
        if relabel_horizon_s > 0:
            for source, target, cell, reward, det, tau in _horizon_edges(
                timeline, decided, masks, relabel_horizon_s
            ):
                add_edge(source, target, cell, reward, det, tau, True)
    furniture = a.get("furniture")
    return Transitions(
        obstacles=a["obstacles"].reshape(len(a["obstacles"]), n_cells).astype(np.float32),
        furniture=None
        if furniture is None
        else furniture.reshape(len(furniture), n_cells).astype(np.float32),
        masks=masks,
        state_obstacles=np.array(states["obstacles"], np.int32),
        state_mask=np.array(states["mask"], np.int32),
        state_robot=np.array(states["robot"], np.int64),
        state_uncertainty=np.stack(states["unc"]) if states["unc"] else np.zeros((0, n_cells)),
        obs_id=np.array(edges["s"], np.int64),
        next_id=np.array(edges["n"], np.int64),
        action=np.array(edges["a"], np.int64),
        reward=np.array(edges["r"], np.float32),
        detections=np.array(edges["d"], np.float32),
        duration_s=np.array(edges["tau"], np.float32),
        relabelled=np.array(edges["relabel"], bool),
    )
