"""``objreg worker``: a warm registration worker, so that ``objreg learn`` skips the start-up.

A cold ``objreg learn`` spends 10-22 s of its budget before the flow starts: importing torch,
torchvision, timm, MLflow and Prefect, and starting a temporary Prefect server. The worker is
one long-lived process that has done all of that once. It is a Prefect task worker
(``prefect.task_worker.serve``) for :func:`learn_request`; ``objreg learn`` submits the request
with ``.delay()`` and waits for its task run. The registration itself is the same
``learn-object`` flow (its lock, checks, resume and gates), run inside the worker; the champion
is resolved from the registry at every request, so a promotion or a rollback made by anyone is
followed.

The worker records itself in ``.objreg/worker.json`` (pid, host, API URL). Without
``PREFECT_API_URL`` it starts a Prefect server of its own on loopback for its lifetime.

Importing this module is cheap (Prefect, no torch): the CLI imports it on the warm path.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import socket
import time
from pathlib import Path
from typing import Any

from prefect import task
from prefect.cache_policies import NO_CACHE

from ml.dataset.fsutil import atomic_write_text
from ml.learn.request import LearnRequest
from ml.workspace import Workspace, process_alive

POLL_S = 0.2  # how often ``objreg learn`` asks for the task run's state
# How long the worker's Prefect server may keep failing the polls (a 503 while its SQLite
# database is busy under load, seen in CI) before ``objreg learn`` gives up waiting.
SERVER_PATIENCE_S = 60.0
REQUEST_TASK = "learn-object-request"

# epoch seconds when this worker last became free: a request sent before it waited in the
# queue until then (the worker runs one request at a time)
_free_since = 0.0


class WorkerGone(RuntimeError):
    """The warm worker stopped while it held a request."""


@task(name=REQUEST_TASK, cache_policy=NO_CACHE, persist_result=True)
def learn_request(workspace: str, label: str, captures: str | None, captures_back: str | None,
                  time_budget_s: float | None, update: bool, review: bool, camera: str | None,
                  replay: str | None, freeze: str | None, export: bool | None, resume: bool,
                  triggered_at: float, queued_s: float = 0.0,
                  submitted_at: float | None = None) -> dict[str, Any]:
    """One ``objreg learn`` request, run by the worker: the learn-object flow, in-process. Its
    arguments are :meth:`ml.learn.request.LearnRequest.arguments` (a task's parameters travel as
    JSON) and ``submitted_at``, the epoch seconds when the client sent it: the time it then
    waited for the request before it adds to the flow's stage ``queued``, outside the budget.
    Without a budget of its own the request gets ``learn.warm_time_budget_s``."""
    global _free_since
    from flows.learn_object import learn_object

    if submitted_at:
        queued_s += max(0.0, _free_since - submitted_at)
    if time_budget_s is None:
        time_budget_s = Workspace(Path(workspace)).load_params().learn.warm_time_budget_s
    try:
        return learn_object(workspace, label, captures, captures_back, time_budget_s, update,
                            review, camera, replay, freeze, export, resume=resume,
                            triggered_at=triggered_at, queued_s=queued_s)
    finally:
        _free_since = time.time()


# -------------------------------------------------------------------------- the record
def read_record(ws: Workspace) -> dict[str, Any] | None:
    """The worker recorded for ``ws`` when it is alive on this host, else None (a stale record
    of a killed worker is ignored)."""
    try:
        record = json.loads(ws.worker_file.read_text(encoding="utf-8"))
        pid, host, url = int(record["pid"]), record["host"], record["api_url"]
    except (OSError, ValueError, KeyError, TypeError):
        return None
    if host != socket.gethostname() or not process_alive(pid) or not url:
        return None
    return record


def _write_record(ws: Workspace, api_url: str) -> None:
    ws.state_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(ws.worker_file, json.dumps({
        "pid": os.getpid(), "host": socket.gethostname(), "api_url": api_url,
        "started_at": time.time(), "workspace": str(ws.root)}, indent=1))


def _remove_record(ws: Workspace) -> None:
    try:
        record = json.loads(ws.worker_file.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return
    if record.get("pid") == os.getpid():  # never another worker's
        ws.worker_file.unlink(missing_ok=True)


# -------------------------------------------------------------------------- the worker
def serve_worker(ws: Workspace, on_ready=print) -> None:
    """Run the warm worker for ``ws`` until interrupted. ``on_ready(message)`` is called once
    everything is imported and the worker takes requests."""
    from prefect.settings import PREFECT_API_URL, temporary_settings
    from prefect.task_worker import serve

    running = read_record(ws)
    if running is not None:
        raise RuntimeError(f"a warm worker already serves {ws.root} (pid {running['pid']}); "
                           "stop it first")
    server = None
    url = os.environ.get("PREFECT_API_URL") or ""
    if not url:
        from prefect.server.api.server import SubprocessASGIServer

        server = SubprocessASGIServer()
        server.start()
        url = server.api_url
    # Ctrl-C and a plain kill both stop it cleanly (the record removed, the server stopped),
    # also when it was started in the background, where SIGINT comes ignored
    signal.signal(signal.SIGINT, signal.default_int_handler)
    signal.signal(signal.SIGTERM, _interrupt)
    started = time.perf_counter()
    import sklearn.linear_model  # noqa: F401 - the new class's row (learn.new_class_init: contrast)
    import torchmetrics.detection  # noqa: F401 - the judge's metric, 1.5-5 s to import (scipy)

    import flows.learn_object  # noqa: F401 - the point of a warm worker: torch & co. imported now

    imported = time.perf_counter() - started
    warmed = warm_up(ws)
    try:
        with temporary_settings({PREFECT_API_URL: url}):
            _write_record(ws, url)
            budget = ws.load_params().learn.warm_time_budget_s
            on_ready(f"warm worker for {ws.root}: pid {os.getpid()}, Prefect API {url} "
                     f"(imports {imported:.1f} s, {warmed}); a request gets "
                     f"{budget:g} s (learn.warm_time_budget_s); Ctrl-C stops it")
            serve(learn_request, limit=1)
    finally:
        _remove_record(ws)
        if server is not None:
            server.stop()


def warm_up(ws: Workspace) -> str:
    """Pay a registration's first-call costs now, not in the first request's budget: MLflow's
    store opened and the champion found (1.5 s the first time in a process, then 0.01 s), its
    checkpoint loaded once (1.5 s, then 0.3 s: the model code's lazy imports) and DVC opened
    (0.7 s, then 0.1 s). Nothing is changed. Returns what it did, for the ready message; a
    workspace without a champion yet is warmed when its first request comes."""
    from flows.learn_request import find_champion
    from ml.dataset.versioning import DataRepo
    from ml.detector.checkpoint import load_checkpoint

    started = time.perf_counter()
    params = ws.load_params()
    try:
        DataRepo(ws, params.workspace).status()  # read-only
        path, champion = find_champion(ws, params)
        load_checkpoint(path)
    except Exception as err:  # noqa: BLE001 - the first request meets (and reports) the problem
        return f"not warmed up: {' '.join(str(err).split())[:120]}"
    return (f"warmed up on {champion['model']} v{champion['version']} in "
            f"{time.perf_counter() - started:.1f} s")


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


# -------------------------------------------------------------------------- the client
def learn_warm(record: dict[str, Any], request: LearnRequest, on_wait=None,
               on_place=None) -> dict[str, Any]:
    """One registration through the worker in ``record``: the request's cheap checks here (a
    bad one is refused without bothering the worker; the champion lookup is left to it), the
    flow there; returns the registration's summary. ``on_wait`` and ``on_place``: see
    :func:`submit_and_wait`."""
    from flows.learn_request import check_request, completed_registration

    stored = check_request(request, champion=False)
    started = time.time()
    submit_and_wait(record, request, on_wait, on_place)
    info = completed_registration(request, stored, started)
    if info is None:
        raise RuntimeError("the warm worker finished, but the registration left no summary")
    return info


def submit_and_wait(record: dict[str, Any], request: LearnRequest, on_wait=None,
                    on_place=None) -> None:
    """Submit ``request`` to the worker in ``record`` and wait for its task run to end; raises
    the registration's error when it failed, :class:`WorkerGone` when the worker died
    meanwhile. ``on_wait(seconds)`` is called at every poll; ``on_place(place)`` whenever the
    request's place in the worker's queue changes while it waits (1 = next, after the running
    one; see :func:`ml.learn.lock.describe_place`). The registration's summary is then on disk
    (``summary.json``)."""
    from prefect.settings import PREFECT_API_URL, temporary_settings

    # Prefect is already imported (the CLI configures its logging): its settings must be
    # pointed at the worker's API explicitly, the environment alone comes too late
    tasks_logger = logging.getLogger("prefect.tasks")  # "Created task run ...": not for operators
    level = tasks_logger.level
    with temporary_settings({PREFECT_API_URL: record["api_url"]}):
        tasks_logger.setLevel(logging.WARNING)
        try:
            future = learn_request.delay(**request.arguments(), submitted_at=time.time())
        finally:
            tasks_logger.setLevel(level)
        _wait(record, future.task_run_id, on_wait, on_place)


def _wait(record: dict[str, Any], task_run_id, on_wait, on_place) -> None:
    import httpx
    from prefect.client.orchestration import get_client

    started = time.perf_counter()
    place, failing_since, state = 0, None, None
    with get_client(sync_client=True) as client:
        while True:
            try:
                state, place = _poll(client, task_run_id, record, place, on_place)
                failing_since = None
            except httpx.HTTPError as error:  # the worker's server is busy: ask again
                failing_since = failing_since or time.perf_counter()
                if time.perf_counter() - failing_since > SERVER_PATIENCE_S:
                    raise WorkerGone(f"the warm worker's Prefect server did not answer for "
                                     f"{SERVER_PATIENCE_S:.0f} s ({error}); rerun objreg learn "
                                     "with --resume") from error
            if state is not None and state.is_final():
                break
            if not process_alive(int(record["pid"])):
                raise WorkerGone(f"the warm worker (pid {record['pid']}) stopped during the "
                                 "registration; rerun objreg learn with --resume")
            if on_wait is not None:
                on_wait(time.perf_counter() - started)
            time.sleep(POLL_S)
    if not state.is_completed():
        error = state.result(raise_on_failure=False)
        if isinstance(error, BaseException):
            raise error
        raise RuntimeError(f"the registration ended {state.name}: {state.message}")


def _poll(client, task_run_id, record: dict[str, Any], place: int, on_place) -> tuple[Any, int]:
    """One look at the request: its task run's state, and its place in the queue while it waits
    (``on_place(place)`` when that changed)."""
    run = client.read_task_run(task_run_id)
    state = run.state
    if on_place is not None and state is not None and not state.is_final() and not state.is_running():
        now = queue_place(client, run, float(record.get("started_at") or 0.0))
        if now != place and now > 0:
            on_place(now)
        place = now
    return state, place


def queue_place(client, run, worker_started_at: float) -> int:
    """How many requests are ahead of the waiting task run ``run`` in the worker's queue: the
    running one and those sent before it, counting only runs sent since the worker started (a
    dead worker's run stays "Running" for ever). 0: none, it starts next."""
    from prefect.client.schemas.filters import (
        TaskRunFilter,
        TaskRunFilterFlowRunId,
        TaskRunFilterName,
        TaskRunFilterState,
        TaskRunFilterStateType,
    )
    from prefect.client.schemas.objects import StateType
    from prefect.client.schemas.sorting import TaskRunSort

    waiting = TaskRunFilter(
        name=TaskRunFilterName(like_=REQUEST_TASK),
        flow_run_id=TaskRunFilterFlowRunId(is_null_=True),  # requests, not the flows' own tasks
        state=TaskRunFilterState(type=TaskRunFilterStateType(
            any_=[StateType.SCHEDULED, StateType.PENDING, StateType.RUNNING])))
    mine = run.expected_start_time or run.created
    ahead = 0
    for other in client.read_task_runs(task_run_filter=waiting, sort=TaskRunSort.EXPECTED_START_TIME_ASC,
                                       limit=200):
        sent = other.expected_start_time or other.created
        if other.id == run.id or sent is None or sent.timestamp() < worker_started_at:
            continue
        if (other.state is not None and other.state.is_running()) or (mine is not None and sent < mine):
            ahead += 1
    return ahead
