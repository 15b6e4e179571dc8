"""Exclusive per-file locks that name their holder: one writer per run folder or dataset.

``fcntl.flock`` belongs to the process, so a killed holder (SIGKILL included) frees the lock and
nothing stale is left behind; the holder's pid is written into the lock file so that whoever
finds it taken can say by whom.
"""

from __future__ import annotations

import fcntl
import os
from pathlib import Path


def take_lock(path: str | Path, *, wait: bool) -> int | str:
    """Take an exclusive lock on ``path`` (created if needed) and record this pid in it.

    Returns the open file descriptor, or, when the lock is held elsewhere and ``wait`` is false,
    the holder's pid as recorded in the file (``"not yet recorded"`` if it has not written it yet).
    """
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | (0 if wait else fcntl.LOCK_NB))
    except BlockingIOError:
        holder = os.read(fd, 64).decode(errors="replace").strip() or "not yet recorded"
        os.close(fd)
        return holder
    os.ftruncate(fd, 0)
    os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
    os.fsync(fd)
    return fd


def release_lock(fd: int) -> None:
    """Clear the recorded pid and release a lock taken by ``take_lock``."""
    os.ftruncate(fd, 0)
    fcntl.flock(fd, fcntl.LOCK_UN)
    os.close(fd)
