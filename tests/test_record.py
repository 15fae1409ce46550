"""MCAP recording: stock-reader round trip, rates and chunk bounds, crash safety, recovery."""

from __future__ import annotations

import json
import math
import signal
import struct
import subprocess
import sys
import textwrap
from pathlib import Path

import cv2
import numpy as np
import pytest
import zstandard
from child_process import default_signals, recorded_poses, wait_until
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.reader import NonSeekingReader, make_reader
from mcap.records import Chunk, ChunkIndex, Message
from mcap_protobuf.decoder import DecoderFactory

from csweep_mj.record.reader import McapScan, RecordingError, has_footer, read_recording
from csweep_mj.record.recover import RECOVERY_METADATA_NAME, recover
from csweep_mj.record.writer import (
    JSON_SCHEMAS,
    RUN_METADATA_NAME,
    SCENE_ATTACHMENT_NAME,
    TOPIC_CAMERA,
    TOPIC_COSTMAP,
    TOPIC_DETECTIONS,
    TOPIC_GOAL,
    TOPIC_METRICS,
    TOPIC_PLAN,
    TOPIC_POSE,
    TOPIC_SCENE,
    TOPIC_SCHEMAS,
    TOPIC_TF,
    EventSource,
    RecorderConfig,
    RecorderError,
    RunMetadata,
    RunRecorder,
    SceneBox,
    SceneCylinder,
    SceneSphere,
)

SCENE_XML = '<mujoco model="tiny"><worldbody><geom type="box" size="1 1 1"/></worldbody></mujoco>'
METADATA = RunMetadata(
    scene_file="tiny.xml",
    scene_xml=SCENE_XML,
    cubicle_pose=(1.5, -2.0, 0.25),
    policy="random",
    policy_card='{"kind": "random"}',
    seed=7,
    command_line="csweep house run --seed 7",
    scene_assets={"mesh.stl": b"solid x\nendsolid x\n"},
)
DURATION_S = 20.0
PHYSICS_STEP_S = 0.01
DECISION_EVERY_S = 2.5
POSE_RATE_HZ = 10.0


def robot_xy_yaw(t_s: float) -> tuple[float, float, float]:
    """A made-up drive: a circle of radius 3 m, one lap per 20 s."""
    angle = 2 * math.pi * t_s / 20.0
    return 3 * math.cos(angle), 3 * math.sin(angle), angle + math.pi / 2


def png_bytes() -> bytes:
    ok, encoded = cv2.imencode(".png", np.full((8, 8, 3), 128, np.uint8))
    assert ok
    return encoded.tobytes()


def record_run(path: Path, config: RecorderConfig | None = None) -> dict[str, object]:
    """Records a 20 s run on every topic; returns what was logged, by topic."""
    logged: dict[str, list] = {topic: [] for topic in TOPIC_SCHEMAS}
    costmap = (np.arange(12, dtype=np.uint8).reshape(3, 4) * 20).astype(np.uint8)
    with RunRecorder(path, METADATA, config) as recorder:
        recorder.log_costmap(0.0, costmap, (-1.0, -2.0), 0.1)
        logged[TOPIC_COSTMAP].append(costmap)
        recorder.log_scene(
            0.0,
            [
                SceneBox("walls", (0.0, 5.0, 0.5), (10.0, 0.1, 1.0)),
                SceneCylinder("furniture", (1.0, 1.0, 0.4), 0.3, 0.8),
                SceneSphere("furniture", (2.0, 1.0, 0.2), 0.2),
                SceneBox("cubicle", (1.5, -2.0, 0.5), (1.2, 1.2, 1.0), yaw_rad=0.25),
            ],
            [EventSource(4, 1.5, -2.0, "desk"), EventSource(9, -3.0, 2.0)],
        )
        logged[TOPIC_SCENE].append(None)
        event_id = 0
        for step in range(round(DURATION_S / PHYSICS_STEP_S)):
            t_s = step * PHYSICS_STEP_S
            if recorder.log_pose(t_s, *robot_xy_yaw(t_s)):
                logged[TOPIC_POSE].append((t_s, *robot_xy_yaw(t_s)))
                logged[TOPIC_TF].append(t_s)
            if step % round(DECISION_EVERY_S / PHYSICS_STEP_S) == 0:
                waypoints = np.array([robot_xy_yaw(t_s + k)[:2] for k in range(5)])
                recorder.log_plan(t_s, waypoints)
                logged[TOPIC_PLAN].append(waypoints)
                q_value = None if event_id % 2 else 0.5 * event_id
                recorder.log_goal(t_s, 17 + event_id, waypoints[-1], q_value)
                logged[TOPIC_GOAL].append((t_s, 17 + event_id, q_value))
                recorder.log_detection(
                    t_s, event_id=event_id, source_id=4, occurred_s=t_s / 2, xy_m=(1.5, -2.0)
                )
                logged[TOPIC_DETECTIONS].append((t_s, event_id))
                recorder.log_metrics(
                    t_s,
                    dps=event_id / max(t_s, 1.0),
                    adt_s=None if event_id == 0 else t_s / 2,
                    detections_total=event_id + 1,
                )
                logged[TOPIC_METRICS].append(t_s)
                event_id += 1
            if recorder.camera_due(t_s):
                recorder.log_image(t_s, png_bytes())
                logged[TOPIC_CAMERA].append(t_s)
    assert recorder.message_counts == {t: len(v) for t, v in logged.items() if v}
    return logged


@pytest.fixture(scope="module")
def recorded(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, object]]:
    path = tmp_path_factory.mktemp("rec") / "run.mcap"
    return path, record_run(path, RecorderConfig(camera_rate_hz=1.0))


def test_stock_reader_decodes_every_channel_with_its_foxglove_or_documented_json_schema(recorded):
    path, logged = recorded
    counts: dict[str, int] = {}
    poses = []
    with path.open("rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        assert summary is not None and summary.statistics.chunk_count >= 2
        for channel in summary.channels.values():
            schema = summary.schemas[channel.schema_id]
            assert schema.name == TOPIC_SCHEMAS[channel.topic]
            if channel.message_encoding == "protobuf":
                assert schema.name.startswith("foxglove.") and schema.encoding == "protobuf"
            else:
                assert (channel.message_encoding, schema.encoding) == ("json", "jsonschema")
                assert json.loads(schema.data) == JSON_SCHEMAS[schema.name]
        for schema, channel, message in reader.iter_messages(log_time_order=True):
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
            if channel.message_encoding == "json":
                body = json.loads(message.data)
                assert set(body) == set(JSON_SCHEMAS[schema.name]["required"])
        stream.seek(0)
        for _, _, message, decoded in make_reader(
            stream, decoder_factories=[DecoderFactory()]
        ).iter_decoded_messages(topics=[TOPIC_POSE]):
            p = decoded.pose
            yaw = 2 * math.atan2(p.orientation.z, p.orientation.w)
            poses.append((message.log_time, p.position.x, p.position.y, yaw))
    assert counts == {topic: len(items) for topic, items in logged.items()}
    expected = np.array(logged[TOPIC_POSE])
    got = np.array(poses)
    np.testing.assert_array_equal(got[:, 0], np.round(expected[:, 0] * 1e9))
    np.testing.assert_array_equal(got[:, 1:3], expected[:, 1:3])
    np.testing.assert_allclose(np.angle(np.exp(1j * (got[:, 3] - expected[:, 3]))), 0, atol=1e-12)


def test_pose_and_camera_rates_follow_simulated_time(recorded):
    _, logged = recorded
    assert len(logged[TOPIC_POSE]) == DURATION_S * POSE_RATE_HZ
    assert len(logged[TOPIC_CAMERA]) == DURATION_S * 1.0
    assert logged[TOPIC_CAMERA][:3] == [0.0, 1.0, 2.0]


def test_read_recording_returns_what_was_logged(recorded):
    path, logged = recorded
    recording = read_recording(path)
    assert not recording.truncated
    assert recording.message_counts == {t: len(v) for t, v in sorted(logged.items())}
    expected_poses = np.array(logged[TOPIC_POSE])
    np.testing.assert_array_equal(recording.pose_t_s, np.round(expected_poses[:, 0] * 1e9) / 1e9)
    np.testing.assert_array_equal(recording.pose_xy_m, expected_poses[:, 1:3])
    for got, expected in zip(recording.plans_xy_m, logged[TOPIC_PLAN], strict=True):
        np.testing.assert_array_equal(got, expected)
    goals = logged[TOPIC_GOAL]
    np.testing.assert_array_equal(recording.goal_cell, [g[1] for g in goals])
    np.testing.assert_array_equal(
        recording.goal_q_value, [math.nan if g[2] is None else g[2] for g in goals]
    )
    np.testing.assert_array_equal(recording.detection_event_id, np.arange(len(goals)))
    np.testing.assert_array_equal(recording.detection_occurred_s, recording.goal_t_s / 2)
    assert np.isnan(recording.metrics_adt_s[0]) and np.all(recording.metrics_adt_s[1:] > 0)
    assert sorted(recording.source_id.tolist()) == [4, 9]
    np.testing.assert_array_equal(recording.source_xy_m[recording.source_id == 9], [[-3.0, 2.0]])
    (costmap,) = recording.costmaps
    np.testing.assert_array_equal(costmap.grid, logged[TOPIC_COSTMAP][0])
    assert costmap.origin_xy_m == (-1.0, -2.0) and costmap.resolution_m == 0.1
    assert recording.scene_xml == SCENE_XML
    assert recording.scene_assets == dict(METADATA.scene_assets)
    run = recording.run_metadata
    assert run["seed"] == "7" and run["cubicle_pose"] == "1.5 -2.0 0.25"
    assert run["command_line"] == METADATA.command_line and run["package_version"]


def test_window_keeps_only_messages_inside_it(recorded):
    recording = read_recording(recorded[0])
    part = recording.between(5.0, 10.0)
    assert part.pose_t_s.min() >= 5.0 and part.pose_t_s.max() <= 10.0
    assert len(part.pose_t_s) == 51
    assert np.all((part.goal_t_s >= 5.0) & (part.goal_t_s <= 10.0)) and len(part.goal_t_s) == 3
    assert len(part.plans_xy_m) == len(part.plan_t_s) == 3
    with pytest.raises(RecordingError, match="starts"):
        recording.between(3.0, 2.0)


def test_same_calls_write_the_same_bytes(tmp_path):
    record_run(tmp_path / "a.mcap")
    record_run(tmp_path / "b.mcap")
    assert (tmp_path / "a.mcap").read_bytes() == (tmp_path / "b.mcap").read_bytes()


def chunk_record_sizes(path: Path, index: ChunkIndex) -> list[int]:
    """Bytes of each record inside a chunk, in order."""
    with path.open("rb") as stream:
        stream.seek(index.chunk_start_offset + 9)
        chunk = Chunk.read(ReadDataStream(stream))
    data = zstandard.decompress(chunk.data, chunk.uncompressed_size)
    sizes, offset = [], 0
    while offset < len(data):
        (length,) = struct.unpack_from("<Q", data, offset + 1)
        sizes.append(9 + length)
        offset += 9 + length
    return sizes


def test_chunks_stay_within_their_byte_and_time_bounds(tmp_path):
    config = RecorderConfig(chunk_size_bytes=4096, max_chunk_span_s=1.5)
    path = tmp_path / "small_chunks.mcap"
    record_run(path, config)
    with path.open("rb") as stream:
        chunk_indexes = make_reader(stream).get_summary().chunk_indexes
    assert len(chunk_indexes) > 10
    for index in chunk_indexes:
        assert index.compression == "zstd"
        assert index.message_end_time - index.message_start_time <= 1.5e9 + PHYSICS_STEP_S * 1e9
        sizes = chunk_record_sizes(path, index)
        assert sum(sizes) == index.uncompressed_size
        assert sum(sizes[:-1]) <= 4096  # the chunk ends with the record that filled it


@pytest.mark.parametrize(
    ("call", "fragment"),
    [
        (lambda r: r.log_pose(float("nan"), 0, 0, 0), "t_s must be finite"),
        (lambda r: r.log_pose(-1.0, 0, 0, 0), "t_s must be >= 0"),
        (lambda r: r.log_plan(0.0, np.zeros((3, 3))), "waypoints_xy_m must be"),
        (lambda r: r.log_plan(0.0, np.zeros((0, 2))), "waypoints_xy_m must be"),
        (lambda r: r.log_costmap(0.0, np.zeros((2, 2)), (0, 0), 0.1), "uint8"),
        (lambda r: r.log_costmap(0.0, np.zeros((2, 2), np.uint8), (0, 0), 0.0), "resolution"),
        (lambda r: r.log_goal(0.0, -1, (0, 0), None), "non-negative integer"),
        (lambda r: r.log_goal(0.0, 1, (0, 0), float("inf")), "q_value must be finite"),
        (lambda r: r.log_image(0.0, b"GIF89a", "png"), "not a png"),
        (lambda r: r.log_image(0.0, png_bytes(), "bmp"), "png or jpeg"),
        (
            lambda r: r.log_detection(1.0, event_id=0, source_id=0, occurred_s=2.0, xy_m=(0, 0)),
            "occurred at 2.0 s, after 1.0 s",
        ),
        (
            lambda r: r.log_scene(0.0, [], [EventSource(1, 0, 0), EventSource(1, 1, 1)]),
            "appears twice",
        ),
    ],
)
def test_bad_input_raises_recorder_error(tmp_path, call, fragment):
    with (
        RunRecorder(tmp_path / "bad.mcap", METADATA) as recorder,
        pytest.raises(RecorderError, match=fragment),
    ):
        call(recorder)


def test_time_going_backwards_and_logging_after_close_are_refused(tmp_path):
    with RunRecorder(tmp_path / "t.mcap", METADATA) as recorder:
        recorder.log_pose(2.0, 0, 0, 0)
        with pytest.raises(RecorderError, match="went backwards"):
            recorder.log_metrics(1.0, dps=0.0, adt_s=None, detections_total=0)
    with pytest.raises(RecorderError, match="not open"):
        recorder.log_pose(3.0, 0, 0, 0)
    with pytest.raises(RecorderError, match="chunk_size_bytes"):
        RecorderConfig(chunk_size_bytes=10)


def test_closing_restores_the_signal_handlers(tmp_path):
    before = {s: signal.getsignal(s) for s in (signal.SIGINT, signal.SIGTERM)}
    recorder = RunRecorder(tmp_path / "s.mcap", METADATA)
    recorder.open()
    assert signal.getsignal(signal.SIGTERM) != before[signal.SIGTERM]
    recorder.close()
    assert {s: signal.getsignal(s) for s in before} == before


@settings(max_examples=60, deadline=None)
@given(times_ms=st.lists(st.integers(0, 20_000), min_size=1, max_size=200))
def test_pose_gate_keeps_the_first_call_of_each_period(times_ms, tmp_path_factory):
    times_ms = sorted(times_ms)
    path = tmp_path_factory.mktemp("gate") / "g.mcap"
    with RunRecorder(path, METADATA, RecorderConfig(handle_signals=False)) as recorder:
        kept = [ms for ms in times_ms if recorder.log_pose(ms / 1000, 0.0, 0.0, 0.0)]
    first_of_period: dict[int, int] = {}
    for ms in times_ms:
        first_of_period.setdefault(ms // 100, ms)  # 10 Hz: one period per 100 ms
    assert kept == sorted(first_of_period.values())


CHILD = textwrap.dedent(
    """
    import math, sys
    import numpy as np
    from csweep_mj.record.writer import RunMetadata, RunRecorder
    metadata = RunMetadata(scene_file="t.xml", scene_xml="<mujoco/>", cubicle_pose=(0, 0, 0),
                           policy="p", policy_card="", seed=0, command_line="child")
    with RunRecorder(sys.argv[1], metadata) as recorder:
        step = 0
        while True:
            t_s = step * 0.1
            recorder.log_pose(t_s, math.cos(t_s), math.sin(t_s), 0.0)
            if step % 20 == 0:
                recorder.log_plan(t_s, np.array([[0.0, 0.0], [t_s, 1.0]]))
                recorder.log_metrics(t_s, dps=0.0, adt_s=None, detections_total=step)
            if step == 100:
                print("ready", flush=True)
            step += 1
    """
)



def start_child(path: Path) -> subprocess.Popen:
    child = subprocess.Popen(
        [sys.executable, "-c", CHILD, str(path)],
        stdout=subprocess.PIPE,
        text=True,
        preexec_fn=default_signals,
    )
    assert child.stdout.readline().strip() == "ready"
    return child


def test_sigkill_leaves_every_complete_chunk_readable_and_recover_indexes_it(tmp_path):
    path = tmp_path / "killed.mcap"
    child = start_child(path)
    wait_until(lambda: recorded_poses(path) > 100, what="100 poses in complete chunks")
    child.kill()
    assert child.wait(timeout=30) == -signal.SIGKILL
    assert not has_footer(path)

    stock_topics = []
    with path.open("rb") as stream, pytest.raises(EndOfFile):
        for _, channel, _ in NonSeekingReader(stream).iter_messages(log_time_order=False):
            stock_topics.append(channel.topic)
    assert stock_topics.count(TOPIC_POSE) > 100

    with pytest.raises(RecordingError, match=r"truncated.*csweep recover"):
        read_recording(path)
    partial = read_recording(path, allow_truncated=True)
    assert partial.truncated

    out = tmp_path / "recovered.mcap"
    summary = recover(path, out)
    assert not summary.had_footer and summary.corrupt_chunks == 0
    assert summary.messages == len(stock_topics)
    assert summary.message_counts[TOPIC_POSE] == stock_topics.count(TOPIC_POSE)
    with out.open("rb") as stream:
        reader = make_reader(stream)
        stats = reader.get_summary().statistics
        assert stats.message_count == summary.messages
        assert stats.chunk_count >= 1
        assert len(list(reader.iter_messages(log_time_order=True))) == summary.messages
    recovered = read_recording(out)
    assert not recovered.truncated
    n = len(recovered.pose_t_s)
    np.testing.assert_array_equal(recovered.pose_t_s, np.round(np.arange(n) * 0.1 * 1e9) / 1e9)
    np.testing.assert_array_equal(recovered.pose_xy_m[:, 0], np.cos(np.arange(n) * 0.1))
    np.testing.assert_array_equal(recovered.pose_xy_m, partial.pose_xy_m)
    assert recovered.metadata[RECOVERY_METADATA_NAME]["source_file"] == "killed.mcap"
    assert recovered.metadata[RUN_METADATA_NAME]["command_line"] == "child"


@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_sigterm_and_sigint_close_the_file_properly(tmp_path, signum):
    path = tmp_path / f"stopped_{signum}.mcap"
    child = start_child(path)  # it has logged 100 poses and handles the signal
    child.send_signal(signum)
    assert child.wait(timeout=30) == -signum
    assert has_footer(path)
    recording = read_recording(path)
    assert not recording.truncated and len(recording.pose_t_s) > 100
    with path.open("rb") as stream:
        stats = make_reader(stream).get_summary().statistics
    assert stats.channel_message_counts and stats.message_count == sum(
        recording.message_counts.values()
    )


def test_recover_of_a_closed_file_copies_every_record(recorded, tmp_path):
    path, logged = recorded
    out = tmp_path / "copy.mcap"
    summary = recover(path, out)
    assert summary.had_footer and summary.bytes_dropped == 0 and summary.stop_reason == ""
    assert summary.message_counts == {t: len(v) for t, v in sorted(logged.items())}
    assert summary.attachments == 1 + len(METADATA.scene_assets)
    original, copy = read_recording(path), read_recording(out)
    np.testing.assert_array_equal(original.pose_xy_m, copy.pose_xy_m)
    assert copy.scene_xml == original.scene_xml and copy.scene_assets == original.scene_assets
    with out.open("rb") as stream:
        names = [a.name for a in make_reader(stream).iter_attachments()]
    assert SCENE_ATTACHMENT_NAME in names


def test_recover_refuses_to_overwrite_its_input(recorded):
    with pytest.raises(RecordingError, match="overwrite its input"):
        recover(recorded[0], recorded[0])


@settings(
    max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture]
)
@given(cut_fraction=st.floats(0.0, 1.0))
def test_a_cut_file_gives_back_a_prefix_of_its_messages(recorded, tmp_path, cut_fraction):
    path, _ = recorded
    data = path.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: max(8, round(cut_fraction * len(data)))])
    full = [(r.channel_id, r.log_time, r.data) for r in McapScan(path) if isinstance(r, Message)]
    scan = McapScan(cut)
    got = [(r.channel_id, r.log_time, r.data) for r in scan if isinstance(r, Message)]
    assert got == full[: len(got)]
    assert scan.corrupt_chunks == 0
    out = tmp_path / "cut_recovered.mcap"
    summary = recover(cut, out)
    assert has_footer(out)
    assert summary.bytes_read + summary.bytes_dropped == len(cut.read_bytes())


@pytest.mark.parametrize(
    ("content", "fragment"),
    [
        (b"", "is empty"),
        (b"\x89MCA", "inside its MCAP magic"),
        (b"PK\x03\x04 not an mcap at all", "not an MCAP file"),
    ],
)
def test_unreadable_files_raise_recording_error(tmp_path, content, fragment):
    path = tmp_path / "bad.mcap"
    path.write_bytes(content)
    with pytest.raises(RecordingError, match=fragment):
        read_recording(path)
    with pytest.raises(RecordingError, match=fragment):
        recover(path, tmp_path / "out.mcap")


def test_missing_truncated_and_poseless_recordings_raise_recording_error(recorded, tmp_path):
    with pytest.raises(RecordingError, match="no such recording"):
        read_recording(tmp_path / "absent.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(recorded[0].read_bytes()[:5000])
    with pytest.raises(RecordingError, match="truncated"):
        read_recording(cut)
    poseless = tmp_path / "poseless.mcap"
    with RunRecorder(poseless, METADATA) as recorder:
        recorder.log_metrics(0.0, dps=0.0, adt_s=None, detections_total=0)
    with pytest.raises(RecordingError, match="no robot poses"):
        read_recording(poseless)


def test_a_damaged_chunk_is_skipped_and_reported(recorded, tmp_path):
    path, _ = recorded
    data = bytearray(path.read_bytes())
    with path.open("rb") as stream:
        first_chunk = make_reader(stream).get_summary().chunk_indexes[0]
    middle = first_chunk.chunk_start_offset + first_chunk.chunk_length // 2
    data[middle] ^= 0xFF
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    with pytest.raises(RecordingError, match="damaged chunk"):
        read_recording(damaged)
    summary = recover(damaged, tmp_path / "fixed.mcap")
    assert summary.corrupt_chunks == 1
    assert summary.orphan_messages > 0  # the first chunk defined the channels
