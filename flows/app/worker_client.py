"""``objreg learn``'s side of the warm worker: its record, and a request over a loopback socket.

A warm request's start-up is this process: Python, the request checks and the trip to the
worker. This module imports the standard library only (no Prefect, no torch), so the trip
costs milliseconds: the worker, which has Prefect imported and its client open, creates the
request's task run (see :mod:`flows.app.worker`), where a client of its own would first spend
1.5 s importing Prefect and 1.2 s on its first ``.delay()`` (measured 2026-12-21).

The conversation is one JSON object a line. The client sends ``{"token", "request",
"submitted_at"}`` (``request``: :meth:`ml.learn.request.LearnRequest.arguments`; ``token``:
the one in the worker's record, a file only its user can read). The worker answers with events:

- ``{"event": "place", "place": n}``: the request waits, ``n`` registrations ahead of it;
- ``{"event": "line", "text": ...}``: a line of the registration's log, its stages as they go;
- ``{"event": "done"}``: registered (the summary is on disk), or ``{"event": "failed",
  "error": ...}``: the registration's error, one line.

A connection that closes before either means the worker stopped.
"""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Callable
from typing import Any

from ml.learn.request import LearnRequest
from ml.workspace import Workspace, process_alive

CONNECT_TIMEOUT_S = 10.0
TICK_S = 0.5  # how often the client checks the worker is alive while it waits for events
PROTOCOL = 1  # the record's "protocol": a worker of another version is not talked to


class WorkerGone(RuntimeError):
    """The warm worker stopped while it held a request."""


class WorkerUnreachable(RuntimeError):
    """The worker's record is there, but nothing listens on its port: the request was not sent."""


class WorkerRefused(RuntimeError):
    """The worker would not take the request (a wrong token, a message it could not read)."""


def read_record(ws: Workspace) -> dict[str, Any] | None:
    """The worker recorded for ``ws`` when it is alive on this host and speaks this protocol,
    else None (a stale record of a killed worker is ignored)."""
    try:
        record = json.loads(ws.worker_file.read_text(encoding="utf-8"))
        pid, host, port = int(record["pid"]), record["host"], int(record["port"])
        fresh = record["protocol"] == PROTOCOL and bool(record["token"]) and port > 0
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if host != socket.gethostname() or not fresh or not process_alive(pid):
        return None
    return record


def learn_warm(record: dict[str, Any], request: LearnRequest,
               on_event: Callable[[dict[str, Any]], None] | None = None,
               on_tick: Callable[[float], None] | None = None) -> dict[str, Any]:
    """One registration through the worker in ``record``: the request's cheap checks here (a
    bad one is refused without bothering the worker; the champion lookup is left to it), the
    flow there; returns the registration's summary. See :func:`send_request`."""
    from flows.learn_request import check_request, completed_registration

    stored = check_request(request, champion=False)
    started = time.time()
    send_request(record, request, on_event, on_tick)
    info = completed_registration(request, stored, started)
    if info is None:
        raise RuntimeError("the warm worker finished, but the registration left no summary")
    return info


def send_request(record: dict[str, Any], request: LearnRequest,
                 on_event: Callable[[dict[str, Any]], None] | None = None,
                 on_tick: Callable[[float], None] | None = None) -> None:
    """Hand ``request`` to the worker in ``record`` and follow it to its end. ``on_event`` gets
    each ``place`` and ``line`` event; ``on_tick(seconds since sent)`` is called about every
    :data:`TICK_S`. Returns when the registration is done; raises its error (one line) when it
    failed, :class:`WorkerUnreachable` when nothing took the request, :class:`WorkerGone` when
    the worker stopped meanwhile."""
    message = {"token": record["token"], "request": request.arguments(), "submitted_at": time.time()}
    started = time.perf_counter()
    try:
        conn = socket.create_connection(("127.0.0.1", int(record["port"])), timeout=CONNECT_TIMEOUT_S)
    except OSError as err:
        raise WorkerUnreachable(f"nothing answers on the warm worker's port {record['port']} "
                                f"({err})") from None
    with conn:
        conn.sendall(json.dumps(message).encode() + b"\n")
        conn.settimeout(TICK_S)
        for event in _events(conn, record, started, on_tick):
            kind = event.get("event")
            if kind == "done":
                return
            if kind in ("failed", "refused"):
                error = WorkerRefused if kind == "refused" else RuntimeError
                raise error(str(event.get("error") or "the registration failed"))
            if on_event is not None:
                on_event(event)
    raise WorkerGone(f"the warm worker (pid {record['pid']}) stopped during the registration; "
                     "rerun objreg learn with --resume")


def _events(conn: socket.socket, record: dict[str, Any], started: float, on_tick):
    """The worker's events (one JSON object a line) as they come, until it closes the
    connection or its process is gone."""
    pending = b""
    while True:
        try:
            chunk = conn.recv(65536)
        except TimeoutError:  # a quiet stretch (training): is the worker still there?
            if not process_alive(int(record["pid"])):
                return
            if on_tick is not None:
                on_tick(time.perf_counter() - started)
            continue
        except OSError:  # reset: the worker died
            return
        if not chunk:
            return
        *lines, pending = (pending + chunk).split(b"\n")
        for line in lines:
            try:
                yield json.loads(line)
            except ValueError:
                continue  # not a line of the protocol: skipped


def worker_record_text(pid: int, port: int, token: str, api_url: str, workspace: str) -> str:
    """The record ``objreg worker`` writes to ``.objreg/worker.json`` (0600: it holds the token)."""
    return json.dumps({"pid": pid, "host": socket.gethostname(), "port": port, "token": token,
                       "protocol": PROTOCOL, "api_url": api_url, "started_at": time.time(),
                       "workspace": workspace}, indent=1)
