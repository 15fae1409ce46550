"""Recording and rendering benchmarks.

* ``record.writer_msgs_per_s.house_mix``: ``RunRecorder`` on a realistic mix (``log_pose`` at a
  50 Hz control rate, kept at 10 Hz; a decision every 8 s with a 40-waypoint plan, a goal and
  metrics; a detection every third decision; a 300 x 300 costmap and the scene at start and
  every 10 minutes), written to a file. Reference: serialising the same messages (read back
  from that file) without writing, in the same process.
* ``record.cost_s_per_sim_s``: the same recording, in seconds of wall time per simulated second.
  Reference: MuJoCo physics alone of the shipped house with the robot (``mj_step`` for one
  simulated second), a lower bound of what a house run costs. The issue's budget (recording
  slows the house run by 10% at most) is relative to the whole run, so this row has no target:
  the ratio is an upper bound of the slow-down.
* ``record.render_s.house_1024``: a 1024 x 1024 top-down picture of the shipped house with the
  overlays of the recorded path (15 simulated minutes, 1 hour without ``quick``; renderer already
  created), target 250 ms. Reference: a bare ``mujoco.Renderer.render()`` of the same size and
  model with MuJoCo's default settings.
* ``record.render_s.house_1024_cold``: ``render_recording`` from a ``Recording`` alone (compiling
  the attached scene, creating the OpenGL context), what ``csweep render`` costs; same reference.
"""

from __future__ import annotations

import json
import math
import tempfile
from pathlib import Path

import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from mcap.records import Channel, Message

from csweep_mj.benchmarks import BenchRow, median_seconds
from csweep_mj.paths import ASSETS_DIR
from csweep_mj.record.reader import McapScan, read_recording
from csweep_mj.record.render import (
    Overlay,
    RenderConfig,
    TopDownRenderer,
    TopDownView,
    choose_gl_backend,
    draw_overlay,
    render_recording,
    scene_bounds_m,
)
from csweep_mj.record.writer import (
    TOPIC_SCHEMAS,
    EventSource,
    RunMetadata,
    RunRecorder,
    SceneBox,
)

HOUSE_SCENE = ASSETS_DIR / "scenes" / "house_default.xml"
RENDER_TARGET_S = 0.250
"""The issue's budget for a 1024 x 1024 picture with its overlays."""
CONTROL_RATE_HZ = 50.0
DECISION_PERIOD_S = 8.0
CUBICLE_MOVE_PERIOD_S = 600.0
PLAN_WAYPOINTS = 40
ROBOT_SPEED_MPS = 0.5
_PROTO_CLASSES = {
    cls.DESCRIPTOR.full_name: cls
    for cls in (FrameTransforms, PoseInFrame, PosesInFrame, Grid, SceneUpdate, CompressedImage)
}


def _tour_xy(t_s: float) -> tuple[float, float]:
    """A smooth drive around the house, inside its 30 m x 30 m floor."""
    angle = ROBOT_SPEED_MPS * t_s / 10.0
    return 10.0 * math.cos(angle) + 3.0 * math.cos(3.1 * angle), 10.0 * math.sin(angle)


def _metadata(scene_xml: str) -> RunMetadata:
    return RunMetadata(
        scene_file=HOUSE_SCENE.name,
        scene_xml=scene_xml,
        cubicle_pose=(-7.5, 7.5, 0.0),
        policy="benchmark",
        policy_card="",
        seed=0,
        command_line="csweep bench",
    )


def record_mix(path: Path, duration_s: float, scene_xml: str) -> int:
    """Records ``duration_s`` simulated seconds of the benchmark mix; returns the message count."""
    rng = np.random.default_rng(0)
    costmap = (rng.random((300, 300)) < 0.1).astype(np.uint8) * 100
    walls = [SceneBox("walls", (0.0, 15.0 * s, 0.5), (30.0, 0.1, 1.0)) for s in (-1, 1)]
    sources = [EventSource(0, -7.5, 8.35, "desk"), EventSource(1, -3.0, 12.5, "fixed")]
    steps_per_decision = round(DECISION_PERIOD_S * CONTROL_RATE_HZ)
    steps_per_move = round(CUBICLE_MOVE_PERIOD_S * CONTROL_RATE_HZ)
    with RunRecorder(path, _metadata(scene_xml)) as recorder:
        for step in range(round(duration_s * CONTROL_RATE_HZ)):
            t_s = step / CONTROL_RATE_HZ
            x_m, y_m = _tour_xy(t_s)
            if step % steps_per_move == 0:
                recorder.log_costmap(t_s, costmap, (-15.0, -15.0), 0.1)
                recorder.log_scene(t_s, walls, sources)
            recorder.log_pose(t_s, x_m, y_m, 0.05 * t_s)
            if step % steps_per_decision == 0:
                decision = step // steps_per_decision
                ahead = np.linspace(t_s, t_s + DECISION_PERIOD_S, PLAN_WAYPOINTS)
                recorder.log_plan(t_s, np.array([_tour_xy(t) for t in ahead]))
                recorder.log_goal(t_s, decision, _tour_xy(ahead[-1]), float(rng.normal()))
                if decision % 3 == 2:
                    recorder.log_detection(
                        t_s,
                        event_id=decision,
                        source_id=decision % 2,
                        occurred_s=t_s / 2,
                        xy_m=(x_m, y_m),
                    )
                recorder.log_metrics(
                    t_s, dps=decision / max(t_s, 1.0), adt_s=t_s / 3, detections_total=decision
                )
    return sum(recorder.message_counts.values())


def _decoded_messages(path: Path) -> list[tuple[str, object]]:
    """Every message of a recording as (encoding, decoded protobuf object or JSON dict)."""
    schemas: dict[int, str] = {}
    decoded = []
    for record in McapScan(path):
        if isinstance(record, Channel):
            schemas[record.id] = TOPIC_SCHEMAS[record.topic]
        elif isinstance(record, Message):
            cls = _PROTO_CLASSES.get(schemas[record.channel_id])
            if cls is None:
                decoded.append(("json", json.loads(record.data)))
            else:
                decoded.append(("protobuf", cls.FromString(record.data)))
    return decoded


def _serialise_all(messages: list[tuple[str, object]]) -> None:
    for encoding, message in messages:
        if encoding == "protobuf":
            message.SerializeToString()
        else:
            json.dumps(message, separators=(",", ":"), sort_keys=True).encode()


def _physics_s_per_sim_s(repeats: int) -> float:
    """Wall seconds of ``mj_step`` per simulated second, shipped house with the robot."""
    import mujoco

    from csweep_mj.sim.scene import load_scene

    scene = load_scene(HOUSE_SCENE)
    steps = round(1.0 / scene.model.opt.timestep)

    def one_sim_second() -> None:
        for _ in range(steps):
            mujoco.mj_step(scene.model, scene.data)

    return median_seconds(one_sim_second, repeats)


def _house_xml() -> str:
    import mujoco

    return mujoco.MjSpec.from_file(str(HOUSE_SCENE)).to_xml()


def _render_rows(recording_path: Path, repeats: int) -> list[BenchRow]:
    import mujoco

    recording = read_recording(recording_path)
    model = mujoco.MjModel.from_xml_string(recording.scene_xml)
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    config = RenderConfig()
    bounds = scene_bounds_m(model, data)
    view = TopDownView.fit(bounds[[0, 1, 3, 4]], config.width_px, config.height_px, 0.5)
    overlay = Overlay.from_recording(recording)
    size_px = config.width_px

    bare_model = mujoco.MjModel.from_xml_string(recording.scene_xml)
    bare_model.vis.global_.offwidth = max(size_px, bare_model.vis.global_.offwidth)
    bare_model.vis.global_.offheight = max(size_px, bare_model.vis.global_.offheight)
    with mujoco.Renderer(bare_model, size_px, size_px) as bare:
        bare.update_scene(data)
        reference_s = median_seconds(bare.render, repeats)
    with TopDownRenderer(
        model, view, (bounds[2], bounds[5]), plane_grid_m=config.plane_grid_m
    ) as r:
        warm_s = median_seconds(
            lambda: draw_overlay(r.render(data), view, overlay, config.style), repeats
        )
    cold_s = median_seconds(lambda: render_recording(recording, config=config), repeats)
    reference_name = f"bare mujoco.Renderer.render() {size_px}x{size_px}, model defaults"
    n_poses = len(recording.pose_t_s)
    return [
        BenchRow(
            name=f"record.render_s.house_{size_px}",
            value=warm_s,
            unit="s",
            reference=reference_s,
            reference_name=reference_name + f"; overlays of {n_poses} poses",
            target=RENDER_TARGET_S,
            higher_is_better=False,
        ),
        BenchRow(
            name=f"record.render_s.house_{size_px}_cold",
            value=cold_s,
            unit="s",
            reference=reference_s,
            reference_name=reference_name + "; compile + GL context + render + overlays",
            target=RENDER_TARGET_S,
            higher_is_better=False,
        ),
    ]


def rows(quick: bool) -> list[BenchRow]:
    """Writer throughput and cost against serialising and physics, and render times."""
    choose_gl_backend()
    repeats = 3 if quick else 7
    duration_s = 900.0 if quick else 3600.0
    scene_xml = _house_xml()
    with tempfile.TemporaryDirectory() as folder:
        path = Path(folder) / "bench.mcap"
        n_messages = record_mix(path, duration_s, scene_xml)
        record_s = median_seconds(lambda: record_mix(path, duration_s, scene_xml), repeats)
        messages = _decoded_messages(path)
        serialise_s = median_seconds(lambda: _serialise_all(messages), repeats)
        physics_s = _physics_s_per_sim_s(repeats)
        render_rows = _render_rows(path, repeats)
    cost_s = record_s / duration_s
    return [
        BenchRow(
            name="record.writer_msgs_per_s.house_mix",
            value=n_messages / record_s,
            unit="msgs/s",
            reference=len(messages) / serialise_s,
            reference_name="serialising the same messages without writing",
        ),
        BenchRow(
            name="record.cost_s_per_sim_s",
            value=cost_s,
            unit="s/sim_s",
            reference=physics_s,
            reference_name="mj_step of the shipped house with the robot, per simulated second",
            higher_is_better=False,
        ),
        *render_rows,
    ]
