"""Crash-safe MCAP recording of a run, in Foxglove's well-known protobuf schemas.

A recording holds, in simulated time (log times are simulated nanoseconds):

    /tf           foxglove.FrameTransforms  world -> base_link, at ``pose_rate_hz``
    /robot/pose   foxglove.PoseInFrame      the robot in ``world``, at ``pose_rate_hz``
    /plan         foxglove.PosesInFrame     the planned path, at each decision
    /goal         csweep.Goal (JSON)        the chosen cell, its centre and its Q-value
    /costmap      foxglove.Grid             at start and whenever the cubicle moves
    /scene        foxglove.SceneUpdate      walls, furniture, cubicle and event sources
    /detections   csweep.Detection (JSON)   one message per detected event
    /metrics      csweep.Metrics (JSON)     DPS, ADT and detections so far, at each decision
    /camera/top   foxglove.CompressedImage  PNG or JPEG, at ``camera_rate_hz`` (off by default)

plus a ``csweep.run`` metadata record and the scene MJCF (and its assets) as attachments.

A team's run (beyond the paper, ``csweep_mj.sim.team_house``) records robot 0 on the topics
above and each robot ``k >= 1`` on its own, in the same schemas (``robot_topic``):
``/robot<k>/pose``, ``/robot<k>/plan`` and ``/robot<k>/goal``, and on ``/tf`` the frame
``robot<k>/base_link``. One robot's recording is what it always was.

The schemas come from ``foxglove-schemas-protobuf``, the precompiled protobuf classes: they are
plain Python messages that the stock ``mcap`` writer takes as bytes, so this module keeps full
control of chunking and of how bytes reach the disk (the ``foxglove-sdk`` writes MCAP from its own
native writer, whose chunks cannot be bounded in simulated time or checked for append-only
writing).

Crash safety: the file is written append-only and unbuffered, one ``os.write`` per record group,
and never seeked. Messages gather in an in-memory chunk that is compressed and written once it
holds ``chunk_size_bytes`` or spans ``max_chunk_span_s`` of simulated time, whichever comes
first; a SIGKILL loses that chunk only. SIGINT and SIGTERM (while recording in the main thread)
close the file properly, then reach the handler that was there before (``KeyboardInterrupt``
for SIGINT, the default termination for SIGTERM).
"""

from __future__ import annotations

import fcntl
import json
import math
import os
import re
import signal
import threading
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType
from typing import Any, Literal, Protocol

import numpy as np
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CubePrimitive_pb2 import CubePrimitive
from foxglove_schemas_protobuf.CylinderPrimitive_pb2 import CylinderPrimitive
from foxglove_schemas_protobuf.FrameTransform_pb2 import FrameTransform
from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
from foxglove_schemas_protobuf.Grid_pb2 import Grid
from foxglove_schemas_protobuf.KeyValuePair_pb2 import KeyValuePair
from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
from foxglove_schemas_protobuf.Pose_pb2 import Pose
from foxglove_schemas_protobuf.PoseInFrame_pb2 import PoseInFrame
from foxglove_schemas_protobuf.PosesInFrame_pb2 import PosesInFrame
from foxglove_schemas_protobuf.Quaternion_pb2 import Quaternion
from foxglove_schemas_protobuf.SceneEntity_pb2 import SceneEntity
from foxglove_schemas_protobuf.SceneEntityDeletion_pb2 import SceneEntityDeletion
from foxglove_schemas_protobuf.SceneUpdate_pb2 import SceneUpdate
from foxglove_schemas_protobuf.SpherePrimitive_pb2 import SpherePrimitive
from foxglove_schemas_protobuf.TextPrimitive_pb2 import TextPrimitive
from foxglove_schemas_protobuf.Vector2_pb2 import Vector2
from foxglove_schemas_protobuf.Vector3_pb2 import Vector3
from google.protobuf.message import Message as ProtoMessage
from google.protobuf.timestamp_pb2 import Timestamp
from mcap.well_known import MessageEncoding, SchemaEncoding
from mcap.writer import LIBRARY_IDENTIFIER, CompressionType, Writer
from mcap_protobuf.schema import build_file_descriptor_set

import csweep_mj

TOPIC_TF = "/tf"
TOPIC_POSE = "/robot/pose"
TOPIC_PLAN = "/plan"
TOPIC_GOAL = "/goal"
TOPIC_COSTMAP = "/costmap"
TOPIC_SCENE = "/scene"
TOPIC_DETECTIONS = "/detections"
TOPIC_METRICS = "/metrics"
TOPIC_CAMERA = "/camera/top"

WORLD_FRAME = "world"
ROBOT_FRAME = "base_link"
CAMERA_FRAME = "camera_top"

RUN_METADATA_NAME = "csweep.run"
SCENE_ATTACHMENT_NAME = "scene.xml"
SCENE_ASSET_PREFIX = "scene/assets/"
SOURCE_ENTITY_PREFIX = "event_source/"
COSTMAP_FIELD_NAME = "cost"

NS_PER_S = 1_000_000_000

GOAL_SCHEMA_NAME = "csweep.Goal"
DETECTION_SCHEMA_NAME = "csweep.Detection"
METRICS_SCHEMA_NAME = "csweep.Metrics"

JSON_SCHEMAS: dict[str, dict[str, Any]] = {
    GOAL_SCHEMA_NAME: {
        "title": GOAL_SCHEMA_NAME,
        "description": "The goal cell chosen at a decision, its centre and its Q-value.",
        "type": "object",
        "properties": {
            "t_s": {"type": "number", "description": "simulated seconds since reset"},
            "cell": {"type": "integer", "description": "flat index into the (H, W) grid"},
            "x_m": {"type": "number", "description": "cell centre, world x"},
            "y_m": {"type": "number", "description": "cell centre, world y"},
            "q_value": {
                "type": ["number", "null"],
                "description": "the policy's value of the cell, null for policies without one",
            },
        },
        "required": ["t_s", "cell", "x_m", "y_m", "q_value"],
    },
    DETECTION_SCHEMA_NAME: {
        "title": DETECTION_SCHEMA_NAME,
        "description": "One detected event.",
        "type": "object",
        "properties": {
            "event_id": {"type": "integer", "description": "unique id of the event in the run"},
            "source_id": {"type": "integer", "description": "the event source that fired it"},
            "occurred_s": {"type": "number", "description": "simulated time it occurred"},
            "detected_s": {"type": "number", "description": "simulated time it was seen"},
            "x_m": {"type": "number", "description": "event position, world x"},
            "y_m": {"type": "number", "description": "event position, world y"},
        },
        "required": ["event_id", "source_id", "occurred_s", "detected_s", "x_m", "y_m"],
    },
    METRICS_SCHEMA_NAME: {
        "title": METRICS_SCHEMA_NAME,
        "description": "Running metrics at a decision.",
        "type": "object",
        "properties": {
            "t_s": {"type": "number", "description": "simulated seconds since reset"},
            "dps": {"type": "number", "description": "detections per second so far"},
            "adt_s": {
                "type": ["number", "null"],
                "description": "average detection time so far, null before any event",
            },
            "detections_total": {"type": "integer", "description": "events detected so far"},
        },
        "required": ["t_s", "dps", "adt_s", "detections_total"],
    },
}

TOPIC_SCHEMAS: dict[str, str] = {
    TOPIC_TF: FrameTransforms.DESCRIPTOR.full_name,
    TOPIC_POSE: PoseInFrame.DESCRIPTOR.full_name,
    TOPIC_PLAN: PosesInFrame.DESCRIPTOR.full_name,
    TOPIC_GOAL: GOAL_SCHEMA_NAME,
    TOPIC_COSTMAP: Grid.DESCRIPTOR.full_name,
    TOPIC_SCENE: SceneUpdate.DESCRIPTOR.full_name,
    TOPIC_DETECTIONS: DETECTION_SCHEMA_NAME,
    TOPIC_METRICS: METRICS_SCHEMA_NAME,
    TOPIC_CAMERA: CompressedImage.DESCRIPTOR.full_name,
}
"""The schema name every topic of a recording carries."""
TOPIC_PROTOS: dict[str, type[ProtoMessage]] = {
    TOPIC_TF: FrameTransforms,
    TOPIC_POSE: PoseInFrame,
    TOPIC_PLAN: PosesInFrame,
    TOPIC_COSTMAP: Grid,
    TOPIC_SCENE: SceneUpdate,
    TOPIC_CAMERA: CompressedImage,
}
"""The protobuf class of each protobuf topic (the others are JSON, ``JSON_SCHEMAS``)."""


@dataclass(frozen=True)
class TopicSchema:
    """How a topic's messages are encoded, as an MCAP channel and a Foxglove channel say it."""

    message_encoding: str
    schema_name: str
    schema_encoding: str
    schema_data: bytes


ROBOT_TOPICS = (TOPIC_POSE, TOPIC_PLAN, TOPIC_GOAL)
"""The topics each robot of a team has its own of (``robot_topic``)."""
_TEAM_TOPIC = re.compile(r"^/robot([1-9][0-9]*)/(pose|plan|goal)$")


def robot_topic(topic: str, robot: int) -> str:
    """Robot ``robot``'s own ``topic`` (one of ``ROBOT_TOPICS``): the topic itself for robot 0,
    ``/robot<k>/pose``, ``/robot<k>/plan`` or ``/robot<k>/goal`` for robot ``k >= 1``."""
    return topic if robot == 0 else f"/robot{robot}/{topic.rsplit('/', 1)[-1]}"


def robot_frame(robot: int) -> str:
    """Robot ``robot``'s frame on /tf: ``base_link``, ``robot<k>/base_link`` for ``k >= 1``."""
    return ROBOT_FRAME if robot == 0 else f"robot{robot}/{ROBOT_FRAME}"


def team_topic_robot(topic: str) -> tuple[int, str] | None:
    """``(k, the single robot's topic)`` for a team robot's own topic, else None."""
    match = _TEAM_TOPIC.match(topic)
    if match is None:
        return None
    return int(match.group(1)), {"pose": TOPIC_POSE, "plan": TOPIC_PLAN, "goal": TOPIC_GOAL}[
        match.group(2)
    ]


def expected_schema(topic: str) -> str | None:
    """The schema name a recording's ``topic`` must have (None for a topic of no recording)."""
    team = team_topic_robot(topic)
    return TOPIC_SCHEMAS.get(topic if team is None else team[1])


def topic_schema(topic: str) -> TopicSchema:
    """The encoding and schema of ``topic`` (one of ``TOPIC_SCHEMAS``, or a team robot's own)."""
    team = team_topic_robot(topic)
    if team is not None:
        return topic_schema(team[1])
    if topic in TOPIC_PROTOS:
        data = build_file_descriptor_set(TOPIC_PROTOS[topic]).SerializeToString()
        return TopicSchema(
            MessageEncoding.Protobuf, TOPIC_SCHEMAS[topic], SchemaEncoding.Protobuf, data
        )
    data = _json_bytes(JSON_SCHEMAS[TOPIC_SCHEMAS[topic]])
    return TopicSchema(MessageEncoding.JSON, TOPIC_SCHEMAS[topic], SchemaEncoding.JSONSchema, data)


class MessageMirror(Protocol):
    """Receives every message a recorder writes, as it writes it (``record.live.LiveView``)."""

    def log(self, topic: str, data: bytes, t_ns: int) -> None:
        """One message of ``topic`` (encoded as ``topic_schema(topic)`` says) at ``t_ns``."""
        ...


_COMPRESSION = {
    "zstd": CompressionType.ZSTD,
    "lz4": CompressionType.LZ4,
    "none": CompressionType.NONE,
}
_IMAGE_MAGIC = {"png": b"\x89PNG\r\n\x1a\n", "jpeg": b"\xff\xd8\xff"}

RGBA = tuple[float, float, float, float]
XYZ = tuple[float, float, float]


class RecorderError(ValueError):
    """A recording was asked for something it cannot write."""


@dataclass(frozen=True)
class RecorderConfig:
    """How a run is recorded."""

    chunk_size_bytes: int = 64 * 1024
    """A chunk is written once its messages hold this many (uncompressed) bytes."""
    max_chunk_span_s: float = 5.0
    """A chunk is also written once it spans this many simulated seconds."""
    compression: Literal["zstd", "lz4", "none"] = "zstd"
    """Chunk compression."""
    pose_rate_hz: float = 10.0
    """Rate of /tf and /robot/pose in simulated time (``log_pose`` calls in between are dropped)."""
    camera_rate_hz: float = 0.0
    """Rate of /camera/top in simulated time; 0 turns the camera off."""
    handle_signals: bool = True
    """Close the file properly on SIGINT/SIGTERM (only when opened in the main thread)."""
    fsync_chunks: bool = False
    """fsync after each chunk, so a power cut (not only a killed process) keeps it."""

    def __post_init__(self) -> None:
        if self.chunk_size_bytes < 1024:
            raise RecorderError(f"chunk_size_bytes must be >= 1024, got {self.chunk_size_bytes}")
        if not self.max_chunk_span_s > 0:
            raise RecorderError(f"max_chunk_span_s must be > 0, got {self.max_chunk_span_s}")
        if self.compression not in _COMPRESSION:
            raise RecorderError(
                f"compression must be one of {sorted(_COMPRESSION)}, got {self.compression!r}"
            )
        if not self.pose_rate_hz > 0:
            raise RecorderError(f"pose_rate_hz must be > 0, got {self.pose_rate_hz}")
        if not self.camera_rate_hz >= 0:
            raise RecorderError(f"camera_rate_hz must be >= 0, got {self.camera_rate_hz}")


@dataclass(frozen=True)
class RunMetadata:
    """What a recording says about its run (written once, at open)."""

    scene_file: str
    """The scene's file name, as the run was given it."""
    scene_xml: str
    """The scene MJCF itself, attached to the recording so it renders on its own."""
    cubicle_pose: tuple[float, float, float]
    """The cubicle's (x_m, y_m, yaw_rad) at the start of the run."""
    policy: str
    """The policy's name."""
    policy_card: str
    """The policy's card (free text, e.g. JSON)."""
    seed: int
    """The run's seed."""
    command_line: str
    """The command line that started the run."""
    scene_assets: Mapping[str, bytes] = field(default_factory=dict)
    """Files the MJCF refers to (meshes, textures), by the name it uses."""

    def as_record(self) -> dict[str, str]:
        """The ``csweep.run`` metadata record (MCAP metadata values are strings)."""
        x_m, y_m, yaw_rad = self.cubicle_pose
        return {
            "scene_file": self.scene_file,
            "cubicle_pose": f"{x_m!r} {y_m!r} {yaw_rad!r}",
            "policy": self.policy,
            "policy_card": self.policy_card,
            "seed": str(self.seed),
            "package_version": csweep_mj.__version__,
            "command_line": self.command_line,
        }


@dataclass(frozen=True)
class SceneBox:
    """A box in the scene (wall, furniture, cubicle)."""

    entity: str
    """The scene entity it belongs to, e.g. ``"walls"`` or ``"cubicle"``."""
    center_xyz_m: XYZ
    """Centre in the world frame."""
    size_xyz_m: XYZ
    """Full edge lengths along its own axes."""
    yaw_rad: float = 0.0
    """Rotation about world z."""
    rgba: RGBA = (0.6, 0.6, 0.6, 1.0)
    """Colour, components in [0, 1]."""


@dataclass(frozen=True)
class SceneCylinder:
    """An upright cylinder in the scene."""

    entity: str
    """The scene entity it belongs to."""
    center_xyz_m: XYZ
    """Centre in the world frame."""
    radius_m: float
    """Radius."""
    height_m: float
    """Height along world z."""
    rgba: RGBA = (0.6, 0.6, 0.6, 1.0)
    """Colour, components in [0, 1]."""


@dataclass(frozen=True)
class SceneSphere:
    """A sphere in the scene."""

    entity: str
    """The scene entity it belongs to."""
    center_xyz_m: XYZ
    """Centre in the world frame."""
    radius_m: float
    """Radius."""
    rgba: RGBA = (0.6, 0.6, 0.6, 1.0)
    """Colour, components in [0, 1]."""


ScenePrimitive = SceneBox | SceneCylinder | SceneSphere


@dataclass(frozen=True)
class EventSource:
    """A place where events occur (drawn as an orange dot, as in the paper's Figure 4)."""

    source_id: int
    """Its id, as detections refer to it."""
    x_m: float
    """World x."""
    y_m: float
    """World y."""
    label: str = ""
    """Free text shown beside it."""


SOURCE_RGBA: RGBA = (1.0, 0.55, 0.0, 1.0)
SOURCE_DIAMETER_M = 0.3


def yaw_quaternion_zw(yaw_rad: float) -> tuple[float, float]:
    """The (z, w) components of the quaternion of a rotation by ``yaw_rad`` about +z (x = y = 0)."""
    half = 0.5 * yaw_rad
    return math.sin(half), math.cos(half)


def yaw_quaternion(yaw_rad: float) -> Quaternion:
    """The quaternion of a rotation by ``yaw_rad`` about +z."""
    z, w = yaw_quaternion_zw(yaw_rad)
    return Quaternion(x=0.0, y=0.0, z=z, w=w)


def seconds_to_ns(t_s: float) -> int:
    """Simulated seconds to the integer nanoseconds MCAP log times use."""
    return round(t_s * NS_PER_S)


def _timestamp(t_ns: int) -> Timestamp:
    seconds, nanos = divmod(t_ns, NS_PER_S)
    return Timestamp(seconds=seconds, nanos=nanos)


def _json_bytes(obj: Mapping[str, Any]) -> bytes:
    return json.dumps(obj, separators=(",", ":"), sort_keys=True, allow_nan=False).encode()


def _finite(name: str, value: float) -> float:
    value = float(value)
    if not math.isfinite(value):
        raise RecorderError(f"{name} must be finite, got {value}")
    return value


def _xy(name: str, xy_m: Sequence[float] | np.ndarray) -> tuple[float, float]:
    arr = np.asarray(xy_m, dtype=np.float64)
    if arr.shape != (2,) or not np.all(np.isfinite(arr)):
        raise RecorderError(f"{name} must be 2 finite numbers, got {xy_m!r}")
    return float(arr[0]), float(arr[1])


def _color(rgba: RGBA) -> Color:
    r, g, b, a = rgba
    return Color(r=r, g=g, b=b, a=a)


def _pose(x_m: float, y_m: float, z_m: float, yaw_rad: float) -> Pose:
    return Pose(position=Vector3(x=x_m, y=y_m, z=z_m), orientation=yaw_quaternion(yaw_rad))


class AppendOnlyFile:
    """A write-only file that is never seeked or buffered: each ``write`` goes to the OS at once.

    The MCAP writer only appends, and what reaches the OS survives the process being killed, so
    a crash leaves every record written so far intact and at most one record cut short at the
    end (which the reader drops).

    A new file is written in place, so that a killed run leaves its records there. A file that
    exists (a ``--force`` replacement), or any file when ``whole_only`` is set, is written
    beside its path under a temporary name and renamed onto it by ``close``: until then the
    earlier file stays as it was, and ``discard`` (a failed run) keeps it.

    Every writer of a path locks it (``flock``, exclusive, on the file at the path) before it
    writes and holds the lock until ``close`` or ``discard``, so a second writer of the same path,
    replacing or not, fails at once and the first one's records stay.
    """

    def __init__(
        self, path: str | Path, fsync_on_flush: bool = False, *, whole_only: bool = False
    ) -> None:
        """Opens ``path`` for appending, locked against a second writer.

        Args:
            path: the file to write.
            fsync_on_flush: whether ``flush`` also fsyncs the file.
            whole_only: write beside ``path`` and rename at ``close`` even when it is new (a
                file that must appear whole or not at all).

        Raises:
            RecorderError: the file cannot be opened, or another process is writing it.
        """
        self.path = Path(path)
        existed = self.path.exists()
        flags = os.O_WRONLY | os.O_CREAT | os.O_APPEND | getattr(os, "O_CLOEXEC", 0)
        self._lock_fd = _locked_open(self.path, flags)
        self._created = not existed
        self._temp: Path | None = None
        fd = self._lock_fd
        if existed or whole_only:
            self._temp = self.path.with_name(f".{self.path.name}.{os.getpid()}.{id(self):x}.tmp")
            try:
                fd = _locked_open(self._temp, flags | os.O_EXCL)
            except RecorderError:
                os.close(self._lock_fd)
                raise
        else:
            os.ftruncate(fd, 0)
        self._fd: int | None = fd
        self._position_bytes = 0
        self._fsync_on_flush = fsync_on_flush

    @property
    def replaces(self) -> bool:
        """Whether the records go to a temporary file renamed onto ``path`` at ``close``."""
        return self._temp is not None

    def write(self, data: bytes | bytearray | memoryview) -> int:
        """Writes all of ``data`` at the end of the file; returns its length."""
        if self._fd is None:
            raise RecorderError("write to a closed recording file")
        view = memoryview(data)
        while view:
            written = os.write(self._fd, view)
            view = view[written:]
        self._position_bytes += len(data)
        return len(data)

    def tell(self) -> int:
        """Bytes written so far (the offset of the next record)."""
        return self._position_bytes

    def flush(self) -> None:
        """Nothing is buffered; fsyncs when asked to at construction."""
        if self._fd is not None and self._fsync_on_flush:
            os.fsync(self._fd)

    def close(self) -> None:
        """Closes the file, renaming a temporary one onto ``path`` first (idempotent).

        Raises:
            OSError: the temporary file cannot be synced or renamed (it is removed, and the
                earlier file stays).
        """
        if self._fd is None:
            return
        if self._temp is not None:
            try:
                os.fsync(self._fd)
                os.replace(self._temp, self.path)
            except OSError:
                self.discard()
                raise
            self._temp = None
        self._release()

    def discard(self) -> None:
        """Closes the file as a failed run's (idempotent): a temporary file is removed, so an
        earlier file stays as it was; a file written in place keeps its records."""
        if self._fd is None:
            return
        if self._temp is not None:
            self._temp.unlink(missing_ok=True)
            if self._created:  # the empty file that held the lock
                self.path.unlink(missing_ok=True)
            self._temp = None
        self._release()

    def _release(self) -> None:
        fd, self._fd = self._fd, None
        if fd is not None and fd != self._lock_fd:
            os.close(fd)
        os.close(self._lock_fd)


def _locked_open(path: Path, flags: int) -> int:
    """``os.open`` then an exclusive, non-blocking ``flock``.

    Raises:
        RecorderError: the file cannot be opened, or another process holds its lock.
    """
    try:
        fd = os.open(path, flags, 0o644)
    except OSError as err:
        raise RecorderError(f"cannot open {path} for writing: {err.strerror}") from err
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError:
        os.close(fd)
        raise RecorderError(f"{path} is being recorded by another process") from None
    return fd


def make_mcap_writer(sink: AppendOnlyFile, config: RecorderConfig) -> Writer:
    """An MCAP writer on ``sink`` with the recording's compression, started and indexed.

    The writer ends a chunk once it holds ``config.chunk_size_bytes``; ``RunRecorder`` also
    ends chunks by simulated time.
    """
    writer = Writer(
        sink,
        chunk_size=config.chunk_size_bytes,
        compression=_COMPRESSION[config.compression],
        enable_crcs=True,
    )
    writer.start(profile="", library=f"csweep_mj/{csweep_mj.__version__} {LIBRARY_IDENTIFIER}")
    return writer


class _RateGate:
    """Lets one call through per period of simulated time, at the first call of each period."""

    def __init__(self, rate_hz: float) -> None:
        self._rate_hz = rate_hz
        self.next_due_s = -math.inf if rate_hz > 0 else math.inf

    def due(self, t_s: float) -> bool:
        return t_s >= self.next_due_s

    def mark(self, t_s: float) -> None:
        self.next_due_s = (math.floor(t_s * self._rate_hz + 1e-9) + 1) / self._rate_hz

    def reopen(self) -> None:
        """Lets every call through (to the checks that refuse it once the recorder is closed)."""
        self.next_due_s = -math.inf


class _SignalDeferral:
    """Holds back a SIGINT/SIGTERM that arrives while the recorder writes, until it is between
    records; then hands it to ``on_signal``."""

    __slots__ = ("_depth", "_on_signal", "_pending")

    def __init__(self, on_signal: Callable[[int], None]) -> None:
        self._on_signal = on_signal
        self._depth = 0
        self._pending: int | None = None

    def deliver(self, signum: int) -> None:
        """Handles ``signum`` now, or once the write in progress is over."""
        self._pending = signum
        if self._depth == 0:
            self._release()

    def __enter__(self) -> None:
        self._depth += 1

    def __exit__(self, *exc_info: object) -> None:
        self._depth -= 1
        if self._depth == 0 and self._pending is not None:
            self._release()

    def _release(self) -> None:
        signum, self._pending = self._pending, None
        self._on_signal(signum)


class RunRecorder:
    """Records a run to an MCAP file; use as a context manager (or ``open``/``close``).

    Every ``log_*`` method takes the simulated time ``t_s`` (seconds since reset, never
    decreasing) and writes one message at log time ``t_s`` in nanoseconds.
    """

    def __init__(
        self,
        path: str | Path,
        metadata: RunMetadata,
        config: RecorderConfig | None = None,
        mirror: MessageMirror | None = None,
    ) -> None:
        """Prepares a recording; nothing is written before ``open``.

        Args:
            path: the MCAP file to write (replaced if it exists).
            metadata: what the recording says about its run.
            config: how to record; the defaults when None.
            mirror: also gets every message as it is written (a live view), or None.
        """
        self._path = Path(path)
        self._mirror = mirror
        self._metadata = metadata
        self._config = config if config is not None else RecorderConfig()
        self._sink: AppendOnlyFile | None = None
        self._writer: Writer | None = None
        self._closed = False
        self._channels: dict[str, int] = {}
        self._counts: dict[str, int] = {}
        self._last_ns = 0
        self._written_bytes = 0
        self._chunk_start_ns: int | None = None
        self._max_chunk_span_ns = seconds_to_ns(self._config.max_chunk_span_s)
        self._pose_gates: dict[int, _RateGate] = {}
        """Each robot's pose rate (robot 0 alone but in a team's run)."""
        self._camera_gate = _RateGate(self._config.camera_rate_hz)
        self._tfs: dict[int, FrameTransforms] = {}
        self._poses: dict[int, PoseInFrame] = {}
        self._guard = _SignalDeferral(self._close_and_reraise)
        self._previous_handlers: dict[int, Any] = {}

    @property
    def path(self) -> Path:
        """The file being written."""
        return self._path

    @property
    def message_counts(self) -> dict[str, int]:
        """Messages written so far, by topic."""
        return dict(self._counts)

    @property
    def is_open(self) -> bool:
        """Whether the recorder takes messages."""
        return self._writer is not None

    def __enter__(self) -> RunRecorder:
        self.open()
        return self

    def __exit__(self, exc_type: object, *exc_info: object) -> None:
        self.close(complete=exc_type is None)

    def open(self) -> None:
        """Creates the file and writes the header, the run metadata and the scene attachments."""
        if self._writer is not None or self._closed:
            raise RecorderError(f"recording {self._path} was already opened")
        self._sink = AppendOnlyFile(self._path, fsync_on_flush=self._config.fsync_chunks)
        self._writer = make_mcap_writer(self._sink, self._config)
        self._writer.add_metadata(RUN_METADATA_NAME, self._metadata.as_record())
        self._writer.add_attachment(
            create_time=0,
            log_time=0,
            name=SCENE_ATTACHMENT_NAME,
            media_type="application/xml",
            data=self._metadata.scene_xml.encode(),
        )
        for name in sorted(self._metadata.scene_assets):
            self._writer.add_attachment(
                create_time=0,
                log_time=0,
                name=SCENE_ASSET_PREFIX + name,
                media_type="application/octet-stream",
                data=bytes(self._metadata.scene_assets[name]),
            )
        self._install_signal_handlers()

    def close(self, complete: bool = True) -> None:
        """Writes the last chunk, the indexes and the footer, and closes the file (idempotent).

        Args:
            complete: False for a run that failed or was interrupted: a recording that replaces
                an earlier file is then dropped and the earlier file stays (``AppendOnlyFile``);
                a new one is closed as usual and keeps every record so far.
        """
        if self._writer is None:
            self._closed = True
            return
        with self._guard:
            writer, sink = self._writer, self._sink
            self._writer, self._sink, self._closed = None, None, True
            for gate in self._pose_gates.values():
                gate.reopen()
            assert sink is not None
            try:
                if complete or not sink.replaces:  # else the earlier file stays (discard)
                    writer.finish()
                    sink.flush()
                    sink.close()
            finally:
                sink.discard()  # after a failure: nothing half-written replaces the old
                self._restore_signal_handlers()

    def camera_due(self, t_s: float) -> bool:
        """Whether a /camera/top image is due at ``t_s`` (always False with the camera off)."""
        return self._camera_gate.due(t_s)

    def log_pose(self, t_s: float, x_m: float, y_m: float, yaw_rad: float, robot: int = 0) -> bool:
        """Writes /tf and /robot/pose if one is due at ``pose_rate_hz``.

        Args:
            t_s: simulated time.
            x_m: robot x in the world frame.
            y_m: robot y in the world frame.
            yaw_rad: robot heading about +z.
            robot: which robot of a team (its own topic and frame, ``robot_topic``).

        Returns:
            Whether the pose was written. Calls between two due times are dropped at once,
            unchecked, so calling this at every physics step costs little.
        """
        gate = self._pose_gates.get(robot)
        if gate is None:
            gate = self._pose_gates[robot] = _RateGate(self._config.pose_rate_hz)
            frame = FrameTransform(parent_frame_id=WORLD_FRAME, child_frame_id=robot_frame(robot))
            self._tfs[robot] = FrameTransforms(transforms=[frame])
            self._poses[robot] = PoseInFrame(frame_id=WORLD_FRAME)
        if t_s < gate.next_due_s:  # the common case, kept cheap; NaN falls through
            return False
        t_ns = self._check_time(t_s)
        x_m, y_m, yaw_rad = float(x_m), float(y_m), float(yaw_rad)
        for name, value in (("x_m", x_m), ("y_m", y_m), ("yaw_rad", yaw_rad)):
            if not math.isfinite(value):
                raise RecorderError(f"{name} must be finite, got {value}")
        seconds, nanos = divmod(t_ns, NS_PER_S)
        qz, qw = yaw_quaternion_zw(yaw_rad)
        tf, pose_in_frame = self._tfs[robot], self._poses[robot]
        transform = tf.transforms[0]
        pose = pose_in_frame.pose
        for stamp, translation, rotation in (
            (transform.timestamp, transform.translation, transform.rotation),
            (pose_in_frame.timestamp, pose.position, pose.orientation),
        ):
            stamp.seconds, stamp.nanos = seconds, nanos
            translation.x, translation.y = x_m, y_m
            rotation.z, rotation.w = qz, qw
        with self._guard:
            self._write_proto(TOPIC_TF, t_ns, tf)
            self._write_proto(robot_topic(TOPIC_POSE, robot), t_ns, pose_in_frame)
            gate.mark(t_s)
        return True

    def log_plan(self, t_s: float, waypoints_xy_m: np.ndarray, robot: int = 0) -> None:
        """Writes /plan: the path the robot is about to drive, each pose facing the next one.

        Args:
            t_s: simulated time of the decision.
            waypoints_xy_m: (K, 2) float, K >= 1, the waypoints in the world frame.
            robot: which robot of a team (its own topic, ``robot_topic``).
        """
        t_ns = self._check_time(t_s)
        points = np.asarray(waypoints_xy_m, dtype=np.float64)
        if points.ndim != 2 or points.shape[1] != 2 or len(points) == 0:
            raise RecorderError(f"waypoints_xy_m must be (K, 2) with K >= 1, got {points.shape}")
        if not np.all(np.isfinite(points)):
            raise RecorderError("waypoints_xy_m must be finite")
        steps = np.diff(points, axis=0)
        yaw = np.arctan2(steps[:, 1], steps[:, 0]) if len(steps) else np.zeros(0)
        yaw = np.append(yaw, yaw[-1] if len(yaw) else 0.0)
        plan = PosesInFrame(
            timestamp=_timestamp(t_ns),
            frame_id=WORLD_FRAME,
            poses=[
                _pose(float(x), float(y), 0.0, float(a))
                for (x, y), a in zip(points, yaw, strict=True)
            ],
        )
        with self._guard:
            self._write_proto(robot_topic(TOPIC_PLAN, robot), t_ns, plan)

    def log_goal(
        self,
        t_s: float,
        cell: int,
        xy_m: Sequence[float] | np.ndarray,
        q_value: float | None,
        robot: int = 0,
    ) -> None:
        """Writes /goal: the cell chosen at a decision.

        Args:
            t_s: simulated time of the decision.
            cell: flat index of the goal cell.
            xy_m: (2,) the cell's centre in the world frame.
            q_value: the policy's value of the cell, None for a policy without values.
            robot: which robot of a team (its own topic, ``robot_topic``).
        """
        t_ns = self._check_time(t_s)
        x_m, y_m = _xy("goal xy_m", xy_m)
        if int(cell) != cell or cell < 0:
            raise RecorderError(f"cell must be a non-negative integer, got {cell!r}")
        q = None if q_value is None else _finite("q_value", q_value)
        body = {"t_s": float(t_s), "cell": int(cell), "x_m": x_m, "y_m": y_m, "q_value": q}
        with self._guard:
            self._write_json(robot_topic(TOPIC_GOAL, robot), t_ns, body)

    def log_costmap(
        self,
        t_s: float,
        grid: np.ndarray,
        origin_xy_m: Sequence[float] | np.ndarray,
        resolution_m: float,
    ) -> None:
        """Writes /costmap.

        Args:
            t_s: simulated time.
            grid: (H, W) uint8; ``grid[r, c]`` covers ``x in origin_x + [c, c+1) * resolution``
                and ``y in origin_y + [r, r+1) * resolution`` (row 0 at the origin, as
                ``foxglove.Grid`` lays rows out).
            origin_xy_m: (2,) world position of the corner of cell (0, 0).
            resolution_m: edge of a cell.
        """
        t_ns = self._check_time(t_s)
        grid = np.asarray(grid)
        if grid.ndim != 2 or grid.dtype != np.uint8 or grid.size == 0:
            raise RecorderError(
                f"grid must be a non-empty (H, W) uint8 array, got {grid.dtype} {grid.shape}"
            )
        ox_m, oy_m = _xy("origin_xy_m", origin_xy_m)
        resolution_m = _finite("resolution_m", resolution_m)
        if resolution_m <= 0:
            raise RecorderError(f"resolution_m must be > 0, got {resolution_m}")
        width = grid.shape[1]
        message = Grid(
            timestamp=_timestamp(t_ns),
            frame_id=WORLD_FRAME,
            pose=_pose(ox_m, oy_m, 0.0, 0.0),
            column_count=width,
            cell_size=Vector2(x=resolution_m, y=resolution_m),
            row_stride=width,
            cell_stride=1,
            fields=[
                PackedElementField(
                    name=COSTMAP_FIELD_NAME, offset=0, type=PackedElementField.NumericType.UINT8
                )
            ],
            data=np.ascontiguousarray(grid).tobytes(),
        )
        with self._guard:
            self._write_proto(TOPIC_COSTMAP, t_ns, message)

    def log_scene(
        self,
        t_s: float,
        primitives: Sequence[ScenePrimitive],
        sources: Sequence[EventSource],
    ) -> None:
        """Writes /scene: the whole scene, replacing what an earlier /scene showed.

        Args:
            t_s: simulated time.
            primitives: boxes, cylinders and spheres, grouped into entities by their ``entity``.
            sources: the event sources, one entity each (``event_source/<id>``).
        """
        t_ns = self._check_time(t_s)
        stamp = _timestamp(t_ns)
        entities: dict[str, SceneEntity] = {}
        for primitive in primitives:
            entity = entities.setdefault(
                primitive.entity,
                SceneEntity(timestamp=stamp, frame_id=WORLD_FRAME, id=primitive.entity),
            )
            _add_primitive(entity, primitive)
        for source in sources:
            entity_id = f"{SOURCE_ENTITY_PREFIX}{int(source.source_id)}"
            if entity_id in entities:
                raise RecorderError(f"event source id {source.source_id} appears twice")
            x_m, y_m = _xy("event source position", (source.x_m, source.y_m))
            entities[entity_id] = SceneEntity(
                timestamp=stamp,
                frame_id=WORLD_FRAME,
                id=entity_id,
                metadata=[
                    KeyValuePair(key="source_id", value=str(int(source.source_id))),
                    KeyValuePair(key="label", value=source.label),
                ],
                spheres=[
                    SpherePrimitive(
                        pose=_pose(x_m, y_m, 0.5 * SOURCE_DIAMETER_M, 0.0),
                        size=Vector3(x=SOURCE_DIAMETER_M, y=SOURCE_DIAMETER_M, z=SOURCE_DIAMETER_M),
                        color=_color(SOURCE_RGBA),
                    )
                ],
                texts=[
                    TextPrimitive(
                        pose=_pose(x_m, y_m, SOURCE_DIAMETER_M + 0.2, 0.0),
                        billboard=True,
                        font_size=14.0,
                        scale_invariant=True,
                        color=_color(SOURCE_RGBA),
                        text=source.label or str(int(source.source_id)),
                    )
                ],
            )
        update = SceneUpdate(
            deletions=[SceneEntityDeletion(timestamp=stamp, type=SceneEntityDeletion.Type.ALL)],
            entities=list(entities.values()),
        )
        with self._guard:
            self._write_proto(TOPIC_SCENE, t_ns, update)

    def log_detection(
        self,
        t_s: float,
        *,
        event_id: int,
        source_id: int,
        occurred_s: float,
        xy_m: Sequence[float] | np.ndarray,
    ) -> None:
        """Writes one /detections message: an event seen at ``t_s``.

        Args:
            t_s: simulated time it was detected.
            event_id: the event's id in the run.
            source_id: the source that fired it.
            occurred_s: simulated time it occurred (<= ``t_s``).
            xy_m: (2,) its position in the world frame.
        """
        t_ns = self._check_time(t_s)
        x_m, y_m = _xy("detection xy_m", xy_m)
        occurred_s = _finite("occurred_s", occurred_s)
        if occurred_s > t_s:
            raise RecorderError(f"event {event_id} occurred at {occurred_s} s, after {t_s} s")
        body = {
            "event_id": int(event_id),
            "source_id": int(source_id),
            "occurred_s": occurred_s,
            "detected_s": float(t_s),
            "x_m": x_m,
            "y_m": y_m,
        }
        with self._guard:
            self._write_json(TOPIC_DETECTIONS, t_ns, body)

    def log_metrics(
        self, t_s: float, *, dps: float, adt_s: float | None, detections_total: int
    ) -> None:
        """Writes /metrics at a decision.

        Args:
            t_s: simulated time of the decision.
            dps: detections per second so far.
            adt_s: average detection time so far, None before any event occurred.
            detections_total: events detected so far.
        """
        t_ns = self._check_time(t_s)
        body = {
            "t_s": float(t_s),
            "dps": _finite("dps", dps),
            "adt_s": None if adt_s is None else _finite("adt_s", adt_s),
            "detections_total": int(detections_total),
        }
        with self._guard:
            self._write_json(TOPIC_METRICS, t_ns, body)

    def log_image(self, t_s: float, image_bytes: bytes, image_format: str = "png") -> None:
        """Writes /camera/top (whether or not ``camera_due``; callers check it to save renders).

        Args:
            t_s: simulated time.
            image_bytes: an encoded PNG or JPEG.
            image_format: ``"png"`` or ``"jpeg"``.
        """
        t_ns = self._check_time(t_s)
        magic = _IMAGE_MAGIC.get(image_format)
        if magic is None:
            raise RecorderError(f"image_format must be png or jpeg, got {image_format!r}")
        if not bytes(image_bytes[: len(magic)]) == magic:
            raise RecorderError(f"image_bytes is not a {image_format} image")
        message = CompressedImage(
            timestamp=_timestamp(t_ns),
            frame_id=CAMERA_FRAME,
            data=bytes(image_bytes),
            format=image_format,
        )
        with self._guard:
            self._write_proto(TOPIC_CAMERA, t_ns, message)
            self._camera_gate.mark(t_s)

    def _check_time(self, t_s: float) -> int:
        if self._writer is None:
            raise RecorderError(f"recording {self._path} is not open")
        t_s = _finite("t_s", t_s)
        if t_s < 0:
            raise RecorderError(f"t_s must be >= 0, got {t_s}")
        t_ns = seconds_to_ns(t_s)
        if t_ns < self._last_ns:
            raise RecorderError(
                f"simulated time went backwards: {t_s} s after {self._last_ns / NS_PER_S} s"
            )
        return t_ns

    def _register(self, topic: str) -> None:
        schema = topic_schema(topic)
        schema_id = self._writer.register_schema(
            name=schema.schema_name, encoding=schema.schema_encoding, data=schema.schema_data
        )
        self._channels[topic] = self._writer.register_channel(
            topic=topic, message_encoding=schema.message_encoding, schema_id=schema_id
        )

    def _write_proto(self, topic: str, t_ns: int, message: ProtoMessage) -> None:
        self._write(topic, t_ns, message.SerializeToString())

    def _write_json(self, topic: str, t_ns: int, body: Mapping[str, Any]) -> None:
        self._write(topic, t_ns, _json_bytes(body))

    def _write(self, topic: str, t_ns: int, data: bytes) -> None:
        if topic not in self._channels:
            self._register(topic)
        if self._mirror is not None:
            self._mirror.log(topic, data, t_ns)
        sequence = self._counts.get(topic, 0)
        self._writer.add_message(
            channel_id=self._channels[topic],
            log_time=t_ns,
            data=data,
            publish_time=t_ns,
            sequence=sequence,
        )
        self._counts[topic] = sequence + 1
        self._last_ns = t_ns
        if self._sink.tell() != self._written_bytes:  # the writer ended a full chunk
            self._chunk_start_ns = None
        if self._chunk_start_ns is None:
            self._chunk_start_ns = t_ns
        elif t_ns - self._chunk_start_ns >= self._max_chunk_span_ns:
            self._writer.flush()
            self._chunk_start_ns = None
        self._written_bytes = self._sink.tell()

    def _install_signal_handlers(self) -> None:
        if not self._config.handle_signals:
            return
        if threading.current_thread() is not threading.main_thread():
            return
        for signum in (signal.SIGINT, signal.SIGTERM):
            previous = signal.getsignal(signum)
            if previous is signal.SIG_IGN or previous is None:
                continue
            self._previous_handlers[signum] = previous
            signal.signal(signum, self._on_signal)

    def _restore_signal_handlers(self) -> None:
        for signum, previous in self._previous_handlers.items():
            signal.signal(signum, previous)
        self._previous_handlers.clear()

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        self._guard.deliver(signum)

    def _close_and_reraise(self, signum: int) -> None:
        """Closes the file (as an interrupted run's), then lets the handler from before see the
        signal."""
        self.close(complete=False)
        signal.raise_signal(signum)


def _add_primitive(entity: SceneEntity, primitive: ScenePrimitive) -> None:
    x_m, y_m, z_m = (float(v) for v in primitive.center_xyz_m)
    if isinstance(primitive, SceneBox):
        sx, sy, sz = (float(v) for v in primitive.size_xyz_m)
        entity.cubes.append(
            CubePrimitive(
                pose=_pose(x_m, y_m, z_m, float(primitive.yaw_rad)),
                size=Vector3(x=sx, y=sy, z=sz),
                color=_color(primitive.rgba),
            )
        )
    elif isinstance(primitive, SceneCylinder):
        diameter_m = 2.0 * float(primitive.radius_m)
        entity.cylinders.append(
            CylinderPrimitive(
                pose=_pose(x_m, y_m, z_m, 0.0),
                size=Vector3(x=diameter_m, y=diameter_m, z=float(primitive.height_m)),
                bottom_scale=1.0,
                top_scale=1.0,
                color=_color(primitive.rgba),
            )
        )
    elif isinstance(primitive, SceneSphere):
        diameter_m = 2.0 * float(primitive.radius_m)
        entity.spheres.append(
            SpherePrimitive(
                pose=_pose(x_m, y_m, z_m, 0.0),
                size=Vector3(x=diameter_m, y=diameter_m, z=diameter_m),
                color=_color(primitive.rgba),
            )
        )
    else:
        raise RecorderError(f"not a scene primitive: {primitive!r}")
