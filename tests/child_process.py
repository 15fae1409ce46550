"""Helpers for tests that start the program in a child process and signal it."""

import signal


def default_signals() -> None:
    """In the child (``preexec_fn``): SIGINT acts as at a terminal, even when the tests were
    started with it ignored (a background job, ``nohup``), which children would inherit."""
    signal.signal(signal.SIGINT, signal.SIG_DFL)
