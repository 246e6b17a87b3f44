"""One registration at a time per workspace: the second waits, then learns on top of the first.

A waiting registration takes a ticket in ``<lock>.queue/`` (a small JSON file named by the time
it arrived) and says its place: how many registrations are ahead of it, the running one
included, counting only tickets of live processes. It says so again when the place changes.
The OS lock decides who goes next, so the place is the arrival order, which the lock nearly
always follows.
"""

from __future__ import annotations

import contextlib
import json
import logging
import os
import socket
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path

from filelock import FileLock, Timeout

from ml.workspace import process_alive

log = logging.getLogger(__name__)

POLL_S = 1.0  # how often a waiting registration looks at the lock and its place


class BusyError(RuntimeError):
    """Another registration held the workspace for longer than the wait allowed."""


class _Ticket:
    """A waiting registration's place in ``folder``; removed when it gets the lock."""

    def __init__(self, folder: Path, label: str) -> None:
        folder.mkdir(parents=True, exist_ok=True)
        name = f"{time.time_ns():020d}-{os.getpid()}-{threading.get_ident()}.json"
        self.path = folder / name
        self.path.write_text(json.dumps({"pid": os.getpid(), "host": socket.gethostname(),
                                         "label": label}), encoding="utf-8")

    def ahead(self) -> int:
        """Live waiting tickets that arrived before this one."""
        count = 0
        for other in sorted(self.path.parent.glob("*.json")):
            if other.name >= self.path.name:
                break
            try:
                info = json.loads(other.read_text(encoding="utf-8"))
            except (OSError, ValueError):
                continue  # being written or removed
            if info.get("host") != socket.gethostname() or process_alive(int(info.get("pid", -1))):
                count += 1
        return count

    def remove(self) -> None:
        self.path.unlink(missing_ok=True)


def describe_place(place: int) -> str:
    """'queued behind the running registration and 1 waiting before this one (place 2 ...)'."""
    waiting = place - 1
    return ("queued behind the running registration"
            + (f" and {waiting} waiting before this one" if waiting else "")
            + f" (place {place} in the queue)")


@contextmanager
def registration_lock(lock_file: Path, timeout_s: float, label: str = "",
                      on_place: Callable[[int], None] | None = None) -> Iterator[float]:
    """Hold ``lock_file`` (an OS file lock: released when the holder dies, even by SIGKILL)
    for a whole registration; yields the seconds spent waiting for it. While waiting,
    ``on_place(place)`` (default: a log warning) hears the queue place, 1 = next, whenever it
    changes.

    Raises:
        BusyError: the lock stayed taken for ``timeout_s``.
    """
    lock_file.parent.mkdir(parents=True, exist_ok=True)
    lock = FileLock(str(lock_file))
    started = time.perf_counter()
    try:
        lock.acquire(timeout=0)
    except Timeout:
        _wait_in_queue(lock, lock_file, timeout_s, label, on_place)
    try:
        yield time.perf_counter() - started
    finally:
        lock.release()


def _wait_in_queue(lock: FileLock, lock_file: Path, timeout_s: float, label: str,
                   on_place: Callable[[int], None] | None) -> None:
    say = on_place or (lambda place: log.warning("another registration is running in this "
                                                 "workspace: %s", describe_place(place)))
    ticket = _Ticket(lock_file.with_name(lock_file.name + ".queue"), label)
    deadline = time.monotonic() + timeout_s
    place = None
    try:
        while True:
            now = ticket.ahead() + 1
            if now != place:
                place = now
                say(place)
            left = deadline - time.monotonic()
            if left <= 0:
                raise BusyError(f"another registration holds {lock_file} (waited {timeout_s:g} s)")
            with contextlib.suppress(Timeout):
                lock.acquire(timeout=min(POLL_S, left))
                return
    finally:
        ticket.remove()
