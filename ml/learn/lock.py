"""One registration at a time per workspace: the second waits, then learns on top of the first."""

from __future__ import annotations

import logging
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

from filelock import FileLock, Timeout

log = logging.getLogger(__name__)


class BusyError(RuntimeError):
    """Another registration held the workspace for longer than the wait allowed."""


@contextmanager
def registration_lock(lock_file: Path, timeout_s: float) -> Iterator[float]:
    """Hold ``lock_file`` (an OS file lock: released when the holder dies, even by SIGKILL)
    for a whole registration; yields the seconds spent waiting for it."""
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(lock_file), timeout=timeout_s)
    started = time.perf_counter()
    try:
        lock.acquire(timeout=0)
    except Timeout:
        log.warning("another registration is running in this workspace: waiting for it")
        try:
            lock.acquire()
        except Timeout:
            raise BusyError(f"another registration holds {lock_file} (waited {timeout_s:g} s)") from None
    try:
        yield time.perf_counter() - started
    finally:
        lock.release()
