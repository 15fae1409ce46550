"""Reads a recording back into arrays, and scans MCAP files record by record, crash or not.

``McapScan`` walks a file's data section in file order and stops cleanly at the first record
that is cut short, so a file left by a killed run (no summary, no footer, a half-written chunk
at the end) still gives every complete chunk back. ``read_recording`` decodes a recording made by
``RunRecorder`` into a ``Recording`` of numpy arrays; by default it refuses a file without a
footer (run ``csweep recover`` on it, or pass ``allow_truncated=True``).
"""

from __future__ import annotations

import io
import json
import math
import struct
from collections.abc import Iterator
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import zstandard
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from google.protobuf.message import DecodeError
from mcap.data_stream import ReadDataStream
from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import (
    Attachment,
    Channel,
    Chunk,
    Header,
    Message,
    Metadata,
    Schema,
)
from mcap.stream_reader import breakup_chunk

from csweep_mj.record.writer import (
    COSTMAP_FIELD_NAME,
    NS_PER_S,
    RUN_METADATA_NAME,
    SCENE_ASSET_PREFIX,
    SCENE_ATTACHMENT_NAME,
    SOURCE_ENTITY_PREFIX,
    TOPIC_COSTMAP,
    TOPIC_DETECTIONS,
    TOPIC_GOAL,
    TOPIC_METRICS,
    TOPIC_PLAN,
    TOPIC_POSE,
    TOPIC_SCENE,
    expected_schema,
    robot_topic,
)

MCAP_MAGIC = b"\x89MCAP0\r\n"
RECORD_PREFIX_BYTES = 9
"""Every MCAP record starts with a 1-byte opcode and an 8-byte length."""

_CHUNK_ERRORS = (McapError, ValueError, struct.error, RuntimeError, zstandard.ZstdError)
"""What decompressing or splitting a damaged chunk raises (CRC mismatch included)."""

ScannedRecord = Header | Schema | Channel | Message | Metadata | Attachment


class RecordingError(ValueError):
    """A file is not a readable recording (missing, empty, not MCAP, truncated, no poses)."""


def _read_body(opcode: int, body: bytes) -> ScannedRecord | Chunk | None:
    """Parses one data-section record; None for records the scan does not need (indexes)."""
    stream = ReadDataStream(io.BytesIO(body))
    readers = {
        Opcode.HEADER: Header.read,
        Opcode.SCHEMA: Schema.read,
        Opcode.CHANNEL: Channel.read,
        Opcode.CHUNK: Chunk.read,
        Opcode.METADATA: Metadata.read,
        Opcode.ATTACHMENT: Attachment.read,
    }
    if opcode == Opcode.MESSAGE:
        return Message.read(stream, len(body))
    reader = readers.get(opcode)
    return None if reader is None else reader(stream)


class McapScan:
    """The records of an MCAP file's data section, in file order, chunks broken up.

    Iterate it once; afterwards ``has_footer``, ``chunks``, ``corrupt_chunks``, ``valid_bytes``
    and ``stop_reason`` say how far the file could be read.
    """

    def __init__(self, path: str | Path) -> None:
        """Checks that ``path`` is a non-empty MCAP file.

        Raises:
            RecordingError: the file is missing, empty or not MCAP.
        """
        self.path = Path(path)
        if not self.path.is_file():
            raise RecordingError(f"{self.path}: no such recording")
        self.file_bytes = self.path.stat().st_size
        if self.file_bytes == 0:
            raise RecordingError(f"{self.path} is empty (0 bytes)")
        with self.path.open("rb") as stream:
            magic = stream.read(len(MCAP_MAGIC))
        if magic != MCAP_MAGIC:
            if MCAP_MAGIC.startswith(magic):
                raise RecordingError(f"{self.path} is truncated inside its MCAP magic")
            raise RecordingError(f"{self.path} is not an MCAP file")
        self.has_footer = False
        self.chunks = 0
        self.corrupt_chunks = 0
        self.valid_bytes = len(MCAP_MAGIC)
        self.stop_reason = ""

    def __iter__(self) -> Iterator[ScannedRecord]:
        with self.path.open("rb") as stream:
            stream.seek(len(MCAP_MAGIC))
            yield from self._records(stream)

    def _records(self, stream: io.BufferedReader) -> Iterator[ScannedRecord]:
        offset = len(MCAP_MAGIC)
        in_summary = False
        while True:
            prefix = stream.read(RECORD_PREFIX_BYTES)
            if not prefix:
                self.stop_reason = "the file ends without a footer"
                return
            cut_short = len(prefix) < RECORD_PREFIX_BYTES
            opcode, length = (0, 0) if cut_short else struct.unpack("<BQ", prefix)
            end = offset + RECORD_PREFIX_BYTES + length
            if cut_short or end > self.file_bytes:
                self.stop_reason = f"the record at byte {offset} is cut short"
                return
            body = stream.read(length)
            if opcode == Opcode.FOOTER:
                self.has_footer = stream.read(len(MCAP_MAGIC)) == MCAP_MAGIC
                self.stop_reason = "" if self.has_footer else "the footer lacks its closing magic"
                self.valid_bytes = end + (len(MCAP_MAGIC) if self.has_footer else 0)
                return
            if opcode == Opcode.DATA_END:
                in_summary = True
            elif not in_summary:
                try:
                    record = _read_body(opcode, body)
                except _CHUNK_ERRORS:
                    self.stop_reason = f"the record at byte {offset} is unreadable"
                    return
                if isinstance(record, Chunk):
                    yield from self._chunk_records(record)
                elif record is not None:
                    yield record
            offset = end
            self.valid_bytes = end

    def _chunk_records(self, chunk: Chunk) -> Iterator[ScannedRecord]:
        try:
            records = breakup_chunk(chunk, validate_crc=True)
        except _CHUNK_ERRORS:
            self.corrupt_chunks += 1
            return
        self.chunks += 1
        yield from records


def has_footer(path: str | Path) -> bool:
    """Whether ``path`` ends with an MCAP footer and magic (a properly closed file)."""
    path = Path(path)
    footer_bytes = RECORD_PREFIX_BYTES + 20
    if path.stat().st_size < 2 * len(MCAP_MAGIC) + footer_bytes:
        return False
    with path.open("rb") as stream:
        stream.seek(-(footer_bytes + len(MCAP_MAGIC)), io.SEEK_END)
        tail = stream.read()
    return tail[0] == Opcode.FOOTER and tail[-len(MCAP_MAGIC) :] == MCAP_MAGIC


@dataclass(frozen=True, eq=False)
class RecordedCostmap:
    """One /costmap message."""

    t_s: float
    """Simulated time it was logged."""
    grid: np.ndarray
    """(H, W) uint8, row 0 at the origin (see ``RunRecorder.log_costmap``)."""
    origin_xy_m: tuple[float, float]
    """World position of the corner of cell (0, 0)."""
    resolution_m: float
    """Edge of a cell."""


@dataclass(frozen=True, eq=False)
class RobotTrack:
    """One robot's own messages in a team's recording (robot ``k >= 1``; robot 0's are the
    ``Recording``'s own fields, with the same names and shapes)."""

    pose_t_s: np.ndarray
    pose_xy_m: np.ndarray
    pose_yaw_rad: np.ndarray
    plan_t_s: np.ndarray
    plans_xy_m: tuple[np.ndarray, ...]
    goal_t_s: np.ndarray
    goal_cell: np.ndarray
    goal_xy_m: np.ndarray
    goal_q_value: np.ndarray

    def between(self, keep: Any) -> RobotTrack:
        """The track cut by ``keep`` (times to bool mask), as ``Recording.between`` cuts."""
        pose, plan, goal = keep(self.pose_t_s), keep(self.plan_t_s), keep(self.goal_t_s)
        return RobotTrack(
            pose_t_s=self.pose_t_s[pose],
            pose_xy_m=self.pose_xy_m[pose],
            pose_yaw_rad=self.pose_yaw_rad[pose],
            plan_t_s=self.plan_t_s[plan],
            plans_xy_m=tuple(p for p, k in zip(self.plans_xy_m, plan, strict=True) if k),
            goal_t_s=self.goal_t_s[goal],
            goal_cell=self.goal_cell[goal],
            goal_xy_m=self.goal_xy_m[goal],
            goal_q_value=self.goal_q_value[goal],
        )


@dataclass(frozen=True, eq=False)
class Recording:
    """A recording as arrays; times are simulated seconds since reset."""

    path: Path
    """The file it was read from."""
    metadata: dict[str, dict[str, str]]
    """Every metadata record, by name (``csweep.run`` among them)."""
    scene_xml: str | None
    """The attached scene MJCF, None without one."""
    scene_assets: dict[str, bytes]
    """Files the MJCF refers to, by name."""
    message_counts: dict[str, int]
    """Messages read, by topic."""
    truncated: bool
    """Whether the file lacked its footer (or had damaged chunks) and was read as far as it goes."""
    pose_t_s: np.ndarray
    """(N,) float64."""
    pose_xy_m: np.ndarray
    """(N, 2) float64."""
    pose_yaw_rad: np.ndarray
    """(N,) float64 in (-pi, pi]."""
    plan_t_s: np.ndarray
    """(P,) float64."""
    plans_xy_m: tuple[np.ndarray, ...]
    """P arrays (K_i, 2) float64, the planned waypoints."""
    goal_t_s: np.ndarray
    """(G,) float64."""
    goal_cell: np.ndarray
    """(G,) int64."""
    goal_xy_m: np.ndarray
    """(G, 2) float64."""
    goal_q_value: np.ndarray
    """(G,) float64, NaN where the policy gave none."""
    detection_event_id: np.ndarray
    """(D,) int64."""
    detection_source_id: np.ndarray
    """(D,) int64."""
    detection_occurred_s: np.ndarray
    """(D,) float64."""
    detection_detected_s: np.ndarray
    """(D,) float64."""
    detection_xy_m: np.ndarray
    """(D, 2) float64."""
    metrics_t_s: np.ndarray
    """(M,) float64."""
    metrics_dps: np.ndarray
    """(M,) float64."""
    metrics_adt_s: np.ndarray
    """(M,) float64, NaN before any event."""
    metrics_detections_total: np.ndarray
    """(M,) int64."""
    source_id: np.ndarray
    """(S,) int64, the event sources of the last /scene."""
    source_xy_m: np.ndarray
    """(S, 2) float64."""
    costmaps: tuple[RecordedCostmap, ...] = field(default_factory=tuple)
    """Every /costmap, in time order."""
    team: tuple[RobotTrack, ...] = ()
    """A team's robots 1, 2, ... (``/robot<k>/pose`` and the others; empty for one robot)."""

    @property
    def tracks(self) -> tuple[RobotTrack, ...]:
        """Every robot's track, robot 0 (this recording's own fields) first."""
        own = RobotTrack(
            self.pose_t_s,
            self.pose_xy_m,
            self.pose_yaw_rad,
            self.plan_t_s,
            self.plans_xy_m,
            self.goal_t_s,
            self.goal_cell,
            self.goal_xy_m,
            self.goal_q_value,
        )
        return (own, *self.team)

    @property
    def run_metadata(self) -> dict[str, str]:
        """The ``csweep.run`` record (empty when missing)."""
        return self.metadata.get(RUN_METADATA_NAME, {})

    def between(self, from_s: float | None = None, to_s: float | None = None) -> Recording:
        """The part of the recording with times in ``[from_s, to_s]`` (None: unbounded).

        Poses, plans, goals and metrics are cut by their time, detections by when they were
        detected; sources, costmaps and metadata are kept whole.
        """
        lo = -math.inf if from_s is None else float(from_s)
        hi = math.inf if to_s is None else float(to_s)
        if lo > hi:
            raise RecordingError(f"the window starts ({lo} s) after it ends ({hi} s)")

        def keep(t_s: np.ndarray) -> np.ndarray:
            return (t_s >= lo) & (t_s <= hi)

        det, met = keep(self.detection_detected_s), keep(self.metrics_t_s)
        own, *team = (track.between(keep) for track in self.tracks)
        return replace(
            self,
            **vars(own),
            detection_event_id=self.detection_event_id[det],
            detection_source_id=self.detection_source_id[det],
            detection_occurred_s=self.detection_occurred_s[det],
            detection_detected_s=self.detection_detected_s[det],
            detection_xy_m=self.detection_xy_m[det],
            metrics_t_s=self.metrics_t_s[met],
            metrics_dps=self.metrics_dps[met],
            metrics_adt_s=self.metrics_adt_s[met],
            metrics_detections_total=self.metrics_detections_total[met],
            team=tuple(team),
        )


def quaternion_yaw(q: Quaternion) -> float:
    """The rotation about +z of a quaternion (exact for pure yaw rotations)."""
    return math.atan2(2.0 * (q.w * q.z + q.x * q.y), 1.0 - 2.0 * (q.y * q.y + q.z * q.z))


def _json(data: bytes) -> dict[str, Any]:
    return json.loads(data)


def _xy_array(rows: list[tuple[float, float]]) -> np.ndarray:
    return np.asarray(rows, dtype=np.float64).reshape(-1, 2)


def _costmap(t_s: float, grid: Grid) -> RecordedCostmap:
    field_names = [f.name for f in grid.fields]
    if field_names != [COSTMAP_FIELD_NAME] or grid.cell_stride != 1:
        raise RecordingError(f"a /costmap has fields {field_names}, not [{COSTMAP_FIELD_NAME}]")
    width = grid.column_count
    height = len(grid.data) // max(grid.row_stride, 1)
    cells = np.frombuffer(grid.data, dtype=np.uint8).reshape(height, grid.row_stride)[:, :width]
    return RecordedCostmap(
        t_s=t_s,
        grid=cells.copy(),
        origin_xy_m=(grid.pose.position.x, grid.pose.position.y),
        resolution_m=grid.cell_size.x,
    )


def _sources(update: SceneUpdate) -> list[tuple[int, float, float]]:
    found = []
    for entity in update.entities:
        if entity.id.startswith(SOURCE_ENTITY_PREFIX) and entity.spheres:
            position = entity.spheres[0].pose.position
            found.append((int(entity.id[len(SOURCE_ENTITY_PREFIX) :]), position.x, position.y))
    return found


def read_recording(path: str | Path, *, allow_truncated: bool = False) -> Recording:
    """Reads a recording made by ``RunRecorder``.

    Args:
        path: the MCAP file.
        allow_truncated: read a file without a footer (a killed run) as far as its complete
            chunks go, instead of refusing it.

    Returns:
        The recording's messages as arrays, with its metadata and scene attachment.

    Raises:
        RecordingError: the file is missing, empty, not MCAP, truncated (unless allowed), has a
            channel with an unexpected schema, or holds no robot poses.
    """
    scan = McapScan(path)
    if not allow_truncated and not has_footer(scan.path):
        raise RecordingError(
            f"{scan.path} is truncated (no footer, the run did not close it): "
            f"recover it with `csweep recover {scan.path} OUT.mcap`"
        )
    schemas: dict[int, Schema] = {}
    topics: dict[int, str] = {}
    metadata: dict[str, dict[str, str]] = {}
    attachments: dict[str, bytes] = {}
    by_topic: dict[str, list[tuple[float, bytes]]] = {}
    orphans = 0
    for record in scan:
        if isinstance(record, Schema):
            schemas[record.id] = record
        elif isinstance(record, Channel):
            expected = expected_schema(record.topic)
            schema = schemas.get(record.schema_id)
            name = schema.name if schema is not None else ""
            if expected is not None and name != expected:
                raise RecordingError(
                    f"{scan.path}: channel {record.topic} has schema {name!r}, expected {expected}"
                )
            topics[record.id] = record.topic
        elif isinstance(record, Message) and record.channel_id not in topics:
            orphans += 1  # its channel was defined in a damaged chunk
        elif isinstance(record, Message):
            topic = topics[record.channel_id]
            by_topic.setdefault(topic, []).append((record.log_time / NS_PER_S, record.data))
        elif isinstance(record, Metadata):
            metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Attachment):
            attachments[record.name] = record.data
    if scan.corrupt_chunks and not allow_truncated:
        raise RecordingError(
            f"{scan.path} has {scan.corrupt_chunks} damaged chunk(s): "
            f"recover what is left with `csweep recover {scan.path} OUT.mcap`"
        )
    if orphans and not allow_truncated:
        raise RecordingError(f"{scan.path} has {orphans} message(s) on undefined channels")
    if not by_topic.get(TOPIC_POSE):
        raise RecordingError(f"{scan.path} holds no robot poses ({TOPIC_POSE})")

    try:
        return _decode(scan, metadata, attachments, by_topic)
    except RecordingError:
        raise
    except (ValueError, KeyError, TypeError, DecodeError) as err:
        raise RecordingError(f"{scan.path}: a message does not decode ({err!r})") from err


def _decode(
    scan: McapScan,
    metadata: dict[str, dict[str, str]],
    attachments: dict[str, bytes],
    by_topic: dict[str, list[tuple[float, bytes]]],
) -> Recording:
    def messages(topic: str) -> list[tuple[float, bytes]]:
        return by_topic.get(topic, [])

    own, *team = [
        _track(
            messages(robot_topic(TOPIC_POSE, k)),
            messages(robot_topic(TOPIC_PLAN, k)),
            messages(robot_topic(TOPIC_GOAL, k)),
        )
        for k in range(_robots(by_topic))
    ]
    detections = [_json(d) for _, d in messages(TOPIC_DETECTIONS)]
    metrics = [_json(d) for _, d in messages(TOPIC_METRICS)]
    scenes = [SceneUpdate.FromString(d) for _, d in messages(TOPIC_SCENE)]
    sources = _sources(scenes[-1]) if scenes else []
    scene_xml = attachments.get(SCENE_ATTACHMENT_NAME)
    return Recording(
        path=scan.path,
        metadata=metadata,
        scene_xml=None if scene_xml is None else scene_xml.decode(),
        scene_assets={
            name[len(SCENE_ASSET_PREFIX) :]: data
            for name, data in attachments.items()
            if name.startswith(SCENE_ASSET_PREFIX)
        },
        message_counts={topic: len(rows) for topic, rows in sorted(by_topic.items())},
        truncated=not scan.has_footer or scan.corrupt_chunks > 0,
        **vars(own),
        detection_event_id=np.array([d["event_id"] for d in detections], dtype=np.int64),
        detection_source_id=np.array([d["source_id"] for d in detections], dtype=np.int64),
        detection_occurred_s=np.array([d["occurred_s"] for d in detections], dtype=np.float64),
        detection_detected_s=np.array([d["detected_s"] for d in detections], dtype=np.float64),
        detection_xy_m=_xy_array([(d["x_m"], d["y_m"]) for d in detections]),
        metrics_t_s=np.array([m["t_s"] for m in metrics], dtype=np.float64),
        metrics_dps=np.array([m["dps"] for m in metrics], dtype=np.float64),
        metrics_adt_s=np.array(
            [math.nan if m["adt_s"] is None else m["adt_s"] for m in metrics], dtype=np.float64
        ),
        metrics_detections_total=np.array([m["detections_total"] for m in metrics], dtype=np.int64),
        source_id=np.array([s[0] for s in sources], dtype=np.int64),
        source_xy_m=_xy_array([(s[1], s[2]) for s in sources]),
        costmaps=tuple(_costmap(t, Grid.FromString(d)) for t, d in messages(TOPIC_COSTMAP)),
        team=tuple(team),
    )


def _robots(by_topic: dict[str, list[tuple[float, bytes]]]) -> int:
    """How many robots a recording holds: robot 0 and each ``/robot<k>/pose`` after it."""
    n = 1
    while robot_topic(TOPIC_POSE, n) in by_topic:
        n += 1
    return n


def _track(
    poses_raw: list[tuple[float, bytes]],
    plans_raw: list[tuple[float, bytes]],
    goals_raw: list[tuple[float, bytes]],
) -> RobotTrack:
    """One robot's poses, plans and goals decoded."""
    poses = [(t, PoseInFrame.FromString(d).pose) for t, d in poses_raw]
    plans = [(t, PosesInFrame.FromString(d)) for t, d in plans_raw]
    goals = [_json(d) for _, d in goals_raw]
    return RobotTrack(
        pose_t_s=np.array([t for t, _ in poses], dtype=np.float64),
        pose_xy_m=_xy_array([(p.position.x, p.position.y) for _, p in poses]),
        pose_yaw_rad=np.array([quaternion_yaw(p.orientation) for _, p in poses]),
        plan_t_s=np.array([t for t, _ in plans], dtype=np.float64),
        plans_xy_m=tuple(
            _xy_array([(p.position.x, p.position.y) for p in plan.poses]) for _, plan in plans
        ),
        goal_t_s=np.array([g["t_s"] for g in goals], dtype=np.float64),
        goal_cell=np.array([g["cell"] for g in goals], dtype=np.int64),
        goal_xy_m=_xy_array([(g["x_m"], g["y_m"]) for g in goals]),
        goal_q_value=np.array(
            [math.nan if g["q_value"] is None else g["q_value"] for g in goals], dtype=np.float64
        ),
    )
