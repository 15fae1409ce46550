"""Records a house run: the bridge between ``HouseWorld``'s observer hooks and ``RunRecorder``."""

from __future__ import annotations

import contextlib
import math
import tempfile
from collections.abc import Iterator
from pathlib import Path
from typing import TYPE_CHECKING, Any

import mujoco
import numpy as np

from csweep_mj.record.writer import (
    EventSource,
    MessageMirror,
    RecorderConfig,
    RunMetadata,
    RunRecorder,
    SceneBox,
    SceneCylinder,
    ScenePrimitive,
    SceneSphere,
)
from csweep_mj.sim.scene import Scene, cubicle_pose

if TYPE_CHECKING:
    from csweep_mj.sim.house_env import HouseWorld

_GEOM = mujoco.mjtGeom
POSE_RATE_HZ = 5.0
"""Recorded robot poses per simulated second: smooth in Foxglove, within 10% of the run's cost."""


def scene_primitives(world: HouseWorld) -> list[ScenePrimitive]:
    """The house's static obstacles and the cubicle as boxes, cylinders and spheres.

    Geoms of other types (meshes, capsules, ellipsoids) are drawn by their bounding box.
    """
    scene = world.scene
    model, data = scene.model, scene.data
    cubicle = set(scene.cubicle_geom_ids.tolist())
    out: list[ScenePrimitive] = []
    for geom in [*scene.static_geom_ids.tolist(), *sorted(cubicle)]:
        entity = "cubicle" if geom in cubicle else "house"
        centre = tuple(float(v) for v in data.geom_xpos[geom])
        rot = data.geom_xmat[geom].reshape(3, 3)
        yaw = math.atan2(rot[1, 0], rot[0, 0])
        rgba = tuple(float(v) for v in model.geom_rgba[geom])
        size = model.geom_size[geom]
        kind = model.geom_type[geom]
        if kind == _GEOM.mjGEOM_CYLINDER:
            out.append(SceneCylinder(entity, centre, float(size[0]), 2 * float(size[1]), rgba))
        elif kind == _GEOM.mjGEOM_SPHERE:
            out.append(SceneSphere(entity, centre, float(size[0]), rgba))
        else:
            half = size if kind == _GEOM.mjGEOM_BOX else model.geom_aabb[geom, 3:]
            full = tuple(2 * float(v) for v in half)
            out.append(SceneBox(entity, centre, full, yaw, rgba))
    return out


class HouseRecorder:
    """Logs a house run to an open ``RunRecorder`` (set it as ``world.observer``).

    Several runs (resets) in one recording follow each other on one clock: a run's times are
    offset by the end of the run before it (``house collect``'s segments).

    Args:
        recorder: the open recorder.
        camera_px: side of the ``/camera/top`` images (rendered at the recorder's camera rate;
            a rate of 0, the default, renders none).
    """

    def __init__(self, recorder: RunRecorder, camera_px: int = 320) -> None:
        self.recorder = recorder
        self.camera_px = camera_px
        self._n_detections = 0
        self._sources_xy = np.zeros((0, 2))
        self._world: HouseWorld | None = None
        self._camera: Any = None
        self._offset_s = 0.0
        """Where this run's time 0 lies on the recording's clock."""
        self._run_end_s = 0.0
        """The latest time of this run logged so far (its own clock)."""

    def close(self) -> None:
        """Frees the camera's OpenGL context (the recorder is closed by its owner)."""
        if self._camera is not None:
            self._camera.close()
            self._camera = None

    def _open_camera(self, world: HouseWorld) -> None:
        from csweep_mj.record.render import TopDownRenderer, TopDownView, scene_bounds_m

        scene = world.scene
        bounds = scene_bounds_m(scene.model, scene.data)
        extent = scene.floor_extent_m
        floor_xy = (extent.x_min_m, extent.y_min_m, extent.x_max_m, extent.y_max_m)
        view = TopDownView.fit(floor_xy, self.camera_px, self.camera_px, margin_m=0.2)
        self._camera = TopDownRenderer(scene.model, view, (float(bounds[2]), float(bounds[5])))

    def on_reset(self, world: HouseWorld) -> None:
        """Logs the costmap, the scene and the sources at the start of the run."""
        if self._world is not None:  # a run before this one: this one starts where it ended
            self._offset_s += self._run_end_s
        self._world, self._run_end_s = world, 0.0
        t_s = self._offset_s + world.time_s
        if self._camera is None and self.recorder.camera_due(t_s):
            self._open_camera(world)
        costmap = world.costmap
        self.recorder.log_costmap(t_s, costmap.grid, costmap.origin_xy_m, costmap.resolution_m)
        self._sources_xy = world.source_positions_m
        sources = [
            EventSource(i, float(x), float(y), label=f"{loc.rate_per_s:.3g}/s")
            for i, ((x, y), loc) in enumerate(zip(self._sources_xy, world.locations, strict=True))
        ]
        self.recorder.log_scene(t_s, scene_primitives(world), sources)
        for robot, pose in enumerate(world.robot_poses()):
            self.recorder.log_pose(t_s, *pose, robot=robot)

    def on_tick(self, t_s: float, pose: tuple[float, float, float], robot: int = 0) -> None:
        """Logs the pose (robot ``robot``'s, of a team), and a top-down image when one is due
        (the recorder keeps the rates; a team's is rendered at robot 0's tick)."""
        self._run_end_s = max(self._run_end_s, t_s)
        t_s += self._offset_s
        self.recorder.log_pose(t_s, *pose, robot=robot)
        if robot == 0 and self._camera is not None and self.recorder.camera_due(t_s):
            import cv2

            assert self._world is not None
            rgb = self._camera.render(self._world.scene.data)
            ok, png = cv2.imencode(".png", cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR))
            if ok:
                self.recorder.log_image(t_s, png.tobytes(), "png")

    def on_decision(
        self,
        t_s: float,
        goal_cell: int,
        goal_xy_m: tuple[float, float],
        plan_xy_m: np.ndarray | None,
        robot: int = 0,
    ) -> None:
        """Logs the goal and, when the robot drives, its plan (robot ``robot``'s, of a team)."""
        t_s += self._offset_s
        self.recorder.log_goal(t_s, goal_cell, goal_xy_m, None, robot=robot)
        if plan_xy_m is not None:
            self.recorder.log_plan(t_s, plan_xy_m, robot=robot)

    def on_detection(self, t_s: float, source: int, occurred_s: float) -> None:
        """Logs one detected event."""
        self.recorder.log_detection(
            self._offset_s + t_s,
            event_id=self._n_detections,
            source_id=source,
            occurred_s=self._offset_s + occurred_s,
            xy_m=self._sources_xy[source],
        )
        self._n_detections += 1

    def on_step(self, world: HouseWorld, info: dict[str, Any]) -> None:
        """Logs the metrics so far at the end of each decision."""
        t_s = world.time_s
        adt = world.metrics.adt(t_s)
        self.recorder.log_metrics(
            self._offset_s + t_s,
            dps=world.metrics.dps(t_s) if t_s > world.metrics.start_s else 0.0,
            adt_s=None if math.isnan(adt) else adt,
            detections_total=int(info["detections_total"]),
        )


def recording_path(
    stack: contextlib.ExitStack, record: str | Path | None, needed: bool
) -> Path | None:
    """The recording a run writes: ``record`` when one is named; else, when the run ``needed``
    one (a live view mirrors a recording, a path image is drawn from one), a scratch file that
    ``stack`` removes on closing; else None."""
    if record is not None:
        return Path(record)
    if not needed:
        return None
    return Path(stack.enter_context(tempfile.TemporaryDirectory())) / "run.mcap"


@contextlib.contextmanager
def open_house_recording(
    path: str | Path,
    scene: Scene,
    *,
    scene_file: str | Path,
    agent: str,
    policy: str | Path | None,
    seed: int,
    command: str,
    pose_rate_hz: float = POSE_RATE_HZ,
    camera_hz: float = 0.0,
    camera_px: int = 320,
    live: MessageMirror | None = None,
) -> Iterator[HouseRecorder]:
    """An open recording of one house run (the world's observer), closed with its index however
    the run ends.

    Args:
        path: the MCAP file to write.
        scene: the run's scene (the cubicle where it stands for the run).
        scene_file: the scene's file, as the command named it.
        agent: the agent's name.
        policy: its checkpoint, or None; a model card beside it (``NAME.md``) is recorded too.
        seed: the run seed.
        command: the command line.
        pose_rate_hz: recorded robot poses per simulated second.
        camera_hz: ``/camera/top`` images per simulated second (0: none).
        camera_px: their size.
        live: a live view that gets every message too (``record.live.LiveView``), or None.
    """
    pose = cubicle_pose(scene)
    metadata = RunMetadata(
        scene_file=str(scene_file),
        scene_xml=scene.mjcf_xml,
        cubicle_pose=tuple(pose) if pose is not None else (math.nan, math.nan, math.nan),
        policy=agent if policy is None else f"{agent}:{policy}",
        policy_card=policy_card(policy),
        seed=seed,
        command_line=command,
    )
    config = RecorderConfig(pose_rate_hz=pose_rate_hz, camera_rate_hz=camera_hz)
    with RunRecorder(path, metadata, config, mirror=live) as recorder:
        observer = HouseRecorder(recorder, camera_px=camera_px)
        try:
            yield observer
        finally:
            observer.close()


def policy_card(policy: str | Path | None) -> str:
    """The model card beside a checkpoint (``NAME.md``), or an empty string."""
    if policy is None:
        return ""
    card = Path(policy).with_suffix(".md")
    return card.read_text() if card.is_file() else ""
