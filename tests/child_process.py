"""Helpers for tests that start the program in a child process and signal it."""

import signal
import time
from collections.abc import Callable
from pathlib import Path


def default_signals() -> None:
    """In the child (``preexec_fn``): SIGINT acts as at a terminal, even when the tests were
    started with it ignored (a background job, ``nohup``), which children would inherit."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def wait_until(condition: Callable[[], bool], timeout_s: float = 120.0, what: str = "") -> None:
    """Polls ``condition`` until it holds (a child got as far as a test needs), failing the test
    after ``timeout_s``: the wait is for a state, not for a fixed time."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s:g} s waiting for {what or condition}")
        time.sleep(0.05)


def recorded_poses(path: Path) -> int:
    """Robot poses in the complete chunks of a recording being written (0 before the first)."""
    from csweep_mj.record.reader import RecordingError, read_recording

    try:
        return int(read_recording(path, allow_truncated=True).pose_t_s.size)
    except (RecordingError, OSError):
        return 0
