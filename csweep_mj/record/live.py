"""A run served live over the Foxglove WebSocket protocol (``--live [HOST:]PORT``).

``LiveView`` is a recorder's mirror (``writer.MessageMirror``): every message the MCAP gets,
with the same topic, encoding and schema (``writer.topic_schema``), is logged on a channel of a
``foxglove-sdk`` WebSocket server (the optional ``live`` extra), so that Foxglove, connected to
``ws://HOST:PORT``, shows the run as it happens. Every topic is advertised when the server
starts (a team's too: each robot's own pose, plan and goal, ``writer.robot_topic``), and the
run waits until a client subscribes to one (the messages sent before would reach nobody: the
scene and the costmap are sent once, at the start). ``speed`` paces simulated time at that many
times real time (None: unpaced); pacing only waits, so the run and its recording are the same
with or without a live view.
"""

from __future__ import annotations

import threading
import time
from typing import Any

from csweep_mj.record.writer import (
    NS_PER_S,
    ROBOT_TOPICS,
    TOPIC_SCHEMAS,
    robot_topic,
    topic_schema,
)


class LiveError(ValueError):
    """A live view that cannot start (no foxglove-sdk, a bad address, a port in use)."""


def parse_address(text: str) -> tuple[str, int]:
    """``[HOST:]PORT`` as (host, port); the host defaults to 127.0.0.1, and port 0 is any free
    port (the server says which).

    Raises:
        LiveError: not of that form, or a port outside 0-65535.
    """
    host, _, port = text.rpartition(":")
    if not port.isdigit() or not 0 <= int(port) < 65536:
        raise LiveError(f"--live takes [HOST:]PORT with a port in 0-65535, got {text!r}")
    return host or "127.0.0.1", int(port)


class LiveView:
    """A Foxglove WebSocket server mirroring a recording (see the module docstring).

    Args:
        host: the address to listen on.
        port: the port (0: any free one; ``port`` tells which).
        speed: simulated seconds per real second (None: unpaced).
        robots: the robots of the runs shown (their own topics are advertised too).

    Raises:
        LiveError: foxglove-sdk is missing, or the server cannot listen there.
    """

    def __init__(
        self, host: str, port: int, speed: float | None = 1.0, robots: int = 1
    ) -> None:
        try:
            import foxglove
        except ImportError:
            raise LiveError("--live needs foxglove-sdk: pip install 'csweep_mj[live]'") from None
        if speed is not None and not speed > 0:
            raise LiveError(f"the live speed must be > 0, got {speed}")
        self.speed = speed
        self._subscribed = threading.Event()
        self._context = foxglove.Context()
        self._channels: dict[str, Any] = {}
        team = [robot_topic(t, k) for k in range(1, robots) for t in ROBOT_TOPICS]
        for topic in [*TOPIC_SCHEMAS, *team]:
            schema = topic_schema(topic)
            self._channels[topic] = foxglove.Channel(
                topic,
                schema=foxglove.Schema(
                    name=schema.schema_name,
                    encoding=schema.schema_encoding,
                    data=schema.schema_data,
                ),
                message_encoding=schema.message_encoding,
                context=self._context,
            )
        view = self

        class _Listener(foxglove.ServerListener):
            def on_subscribe(self, client: Any, channel: Any) -> None:
                view._subscribed.set()

        try:
            self._server = foxglove.start_server(
                name="csweep", host=host, port=port, context=self._context,
                server_listener=_Listener(),
            )
        except Exception as exc:  # the SDK raises its own error types for a busy port
            raise LiveError(f"cannot serve on {host}:{port}: {exc}") from None
        self.host = host
        self.port = int(self._server.port)
        self._start_wall_s: float | None = None
        self._start_ns = 0

    @property
    def url(self) -> str:
        """Where Foxglove connects."""
        return f"ws://{self.host}:{self.port}"

    def wait_for_client(self, timeout_s: float | None = None) -> bool:
        """Blocks until a client subscribes to a topic; returns whether one did in time."""
        return self._subscribed.wait(timeout_s)

    def log(self, topic: str, data: bytes, t_ns: int) -> None:
        """Sends one message, first waiting until real time catches up with ``speed``."""
        if self.speed is not None:
            now = time.monotonic()
            if self._start_wall_s is None:
                self._start_wall_s, self._start_ns = now, t_ns
            due = self._start_wall_s + (t_ns - self._start_ns) / NS_PER_S / self.speed
            if due > now:
                time.sleep(due - now)
        self._channels[topic].log(data, log_time=t_ns)

    def restart_clock(self) -> None:
        """Paces the next message as a run's first (each run of a grid starts at time 0)."""
        self._start_wall_s = None

    def close(self) -> None:
        """Stops the server."""
        self._server.stop()
