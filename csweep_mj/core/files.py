"""Files written whole or not at all (physics-free, so that every layer can use it)."""

from __future__ import annotations

import fcntl
import os
import uuid
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import BinaryIO


def atomic_write(path: str | Path, write: Callable[[BinaryIO], None]) -> None:
    """``write`` into a temporary file beside ``path``, then ``os.replace`` it onto ``path``.

    A reader (or a run killed mid-write) sees the old file or the new one, never half of one.
    The file gets the usual permissions (the process's umask), like any file it writes.
    """
    path = Path(path)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.{uuid.uuid4().hex[:8]}.tmp")
    try:
        with open(tmp, "xb") as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp, path)
    except OSError as err:  # a full disk, a size limit, a read-only folder: name the file
        tmp.unlink(missing_ok=True)
        raise OSError(err.errno, f"cannot write {path}: {err.strerror or err}") from None
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise


class FileBusyError(ValueError):
    """Another process is writing the file."""


@contextmanager
def exclusive_lock(path: str | Path, what: str) -> Iterator[None]:
    """Holds an exclusive lock on ``path`` for the block, through ``<path>.lock`` beside it
    (``flock``, so a killed process frees it), removed again at the end.

    The lock file is locked before it is trusted: one that another process removed meanwhile
    (it finished) is opened again, so two holders never lock two different files.

    Args:
        path: the file the lock guards (for example a policy written by ``atomic_write``,
            whose inode changes at every write).
        what: what the other process is doing, for the message ("trained").

    Raises:
        FileBusyError: another process holds the lock.
    """
    lock_path = Path(f"{path}.lock")
    while True:
        fd = os.open(lock_path, os.O_RDWR | os.O_CREAT | getattr(os, "O_CLOEXEC", 0), 0o644)
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            raise FileBusyError(f"{path} is being {what} by another process") from None
        try:
            same = os.fstat(fd).st_ino == os.stat(lock_path).st_ino
        except FileNotFoundError:
            same = False
        if same:
            break
        os.close(fd)  # the holder before us removed it as we opened it: take the new one
    try:
        yield
    finally:
        lock_path.unlink(missing_ok=True)
        os.close(fd)
