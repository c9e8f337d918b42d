"""One retrain at a time: an exclusive, non-blocking flock held for the whole run.

flock locks belong to the open file, so a killed run releases its lock with its process: a stale
lock file never blocks the next run. The holder writes its pid into the file, for the message.
"""

from __future__ import annotations

import contextlib
import fcntl
import os
from collections.abc import Iterator
from pathlib import Path


class RetrainLocked(RuntimeError):
    """Another retrain holds the lock."""


@contextlib.contextmanager
def hold_lock(path: str | Path) -> Iterator[Path]:
    """Hold an exclusive flock on `path` (created if missing) until the block ends; RetrainLocked if taken."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    try:
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = os.pread(fd, 64, 0).decode(errors="replace").strip() or "unknown"
            raise RetrainLocked(f"{path}: another retrain (pid {holder}) holds the lock; not starting") from None
        os.ftruncate(fd, 0)
        os.pwrite(fd, f"{os.getpid()}\n".encode(), 0)
        yield path
    finally:
        os.close(fd)  # closing the descriptor releases the lock
