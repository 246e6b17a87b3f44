"""``objreg worker``: a warm registration worker, so that ``objreg learn`` skips the start-up.

A cold ``objreg learn`` spends 10-22 s of its budget before the flow starts: importing torch,
torchvision, timm, MLflow and Prefect, and starting a temporary Prefect server. The worker is
one long-lived process that has done all of that once. It is a Prefect task worker
(``prefect.task_worker.serve``) for :func:`learn_request`, one request at a time; the
registration itself is the same ``learn-object`` flow (its lock, checks, resume and gates), run
inside the worker; the champion is resolved from the registry at every request, so a
promotion or a rollback made by anyone is followed.

``objreg learn`` reaches it through a loopback socket (:mod:`flows.app.worker_client`, the
standard library only): the worker's door (:class:`RequestDoor`) submits the request as the
task's run (``.delay()``), tells the client its place in the queue, forwards the
registration's log lines and its outcome. Anyone with Prefect can submit ``learn_request``
with ``.delay(request=LearnRequest(...).arguments())`` too; both meet in the same queue.

The worker records itself in ``.objreg/worker.json`` (pid, host, port, token, API URL; only its
user can read it). Without ``PREFECT_API_URL`` it starts a Prefect server of its own on
loopback for its lifetime.
"""

from __future__ import annotations

import dataclasses
import hmac
import json
import logging
import os
import secrets
import signal
import socketserver
import threading
import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from prefect import task
from prefect.cache_policies import NO_CACHE

from flows.app.worker_client import WorkerGone, read_record, worker_record_text
from ml.dataset.fsutil import atomic_write_text
from ml.learn.request import LearnRequest
from ml.workspace import Workspace, process_alive

POLL_S = 0.2  # how often the door asks for a request's task run state
# How long the worker's Prefect server may keep failing the polls (a 503 while its SQLite
# database is busy under load, seen in CI) before the request is given up on.
SERVER_PATIENCE_S = 60.0
REQUEST_TASK = "learn-object-request"
MAX_MESSAGE = 1 << 20  # bytes: a request is a few hundred

# epoch seconds when this worker last became free: a request sent before it waited in the
# queue until then (the worker runs one request at a time)
_free_since = 0.0
# the task run id of the request running now: whose log lines the door forwards
_running_request: str | None = None


@task(name=REQUEST_TASK, cache_policy=NO_CACHE, persist_result=True)
def learn_request(request: dict[str, Any], submitted_at: float | None = None) -> dict[str, Any]:
    """One ``objreg learn`` request, run by the worker: the learn-object flow, in-process.

    Args:
        request: :meth:`ml.learn.request.LearnRequest.arguments` (a task's parameters travel as
            JSON); without a budget of its own it gets ``learn.warm_time_budget_s``.
        submitted_at: epoch seconds when the client sent it: the time it then waited for the
            request before it adds to the flow's stage ``queued``, outside the budget.

    Returns:
        the flow's summary (:class:`flows.reports.LearnSummary` as a dict).
    """
    global _free_since, _running_request
    from prefect.runtime import task_run

    from flows.learn_object import learn_object

    _running_request = str(task_run.id)
    asked = LearnRequest(**request)
    queued_s = asked.queued_s + (max(0.0, _free_since - submitted_at) if submitted_at else 0.0)
    budget = asked.time_budget_s
    if budget is None:
        budget = Workspace(Path(asked.workspace)).load_params().learn.warm_time_budget_s
    asked = dataclasses.replace(asked, time_budget_s=budget, queued_s=queued_s)
    try:
        return learn_object(**asked.arguments())
    finally:
        _free_since = time.time()
        _running_request = None


# -------------------------------------------------------------------------- the record
def _write_record(ws: Workspace, api_url: str, port: int, token: str) -> None:
    ws.state_dir.mkdir(parents=True, exist_ok=True)
    # atomic_write_text's temporary file is created 0600, and the rename keeps that
    atomic_write_text(ws.worker_file, worker_record_text(os.getpid(), port, token, api_url, str(ws.root)))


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
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401 - the learning curve drawn after registering, 0.65 s
    import scipy.stats  # noqa: F401 - the judge's confusion bar, 0.75 s to import
    import sklearn.covariance  # noqa: F401 - the unknown rule fitted by the judge, 1.0 s to import

    import flows.learn_object  # noqa: F401 - the point of a warm worker: torch & co. imported now

    imported = time.perf_counter() - started
    warmed = warm_up(ws)
    door = RequestDoor(url, float(time.time()))
    threading.Thread(target=door.serve_forever, name="request-door", daemon=True).start()
    try:
        with temporary_settings({PREFECT_API_URL: url}):
            start_prefect_emitters()  # before a request can arrive: see there
            _write_record(ws, url, door.port, door.token)
            budget = ws.load_params().learn.warm_time_budget_s
            on_ready(f"warm worker for {ws.root}: pid {os.getpid()}, Prefect API {url}, requests "
                     f"on 127.0.0.1:{door.port} (imports {imported:.1f} s, {warmed}); a request "
                     f"gets {budget:g} s (learn.warm_time_budget_s); Ctrl-C stops it")
            serve(learn_request, limit=1)
    finally:
        _remove_record(ws)
        door.shutdown()
        door.server_close()
        if server is not None:
            server.stop()


def start_prefect_emitters() -> None:
    """Start Prefect's event and log emitters now, from this thread and under its settings.
    Prefect 3 makes each on its first use: under one lock that all its queue services share,
    it asks the global event loop to start it and waits. A request's first ``.delay()`` emits
    from the request thread just as the task worker, on that loop, receives the run and emits
    too; the loop then blocks on the lock, the start never runs, and both wait forever (the
    first log of a flow run, in another thread, can race the same way). Seen on 2026-12-22: a
    warm worker sat on its first request for 15 minutes, the client waiting."""
    from prefect.events.worker import EventsWorker
    from prefect.logging.handlers import APILogWorker

    EventsWorker.instance()
    APILogWorker.instance()


def warm_up(ws: Workspace) -> str:
    """Pay a registration's first-call costs now, not in the first request's budget: MLflow's
    store opened and the champion found (1.5 s the first time in a process, then 0.01 s), its
    checkpoint loaded once (1.5 s, then 0.3 s: the model code's lazy imports), DVC opened
    (0.7 s, then 0.1 s) and a judgement rehearsed on a few gate images (the first in a process
    took 5.5 s against 3.5-3.7 s on 98 sim gate images). Then the whole judgement is rehearsed
    and its speed saved for the first request's budget: this process's speed, where priming's
    came from another (on ETH-80 the warm judge took 7.3-9.5 s against priming's 6.2, and
    overran 38 s budgets, 2026-12-22/23). Nothing but the caches and that speed is changed.
    Returns what it did, for the ready message; a workspace without a champion yet is warmed
    when its first request comes."""
    from flows.learn_request import find_champion
    from ml.dataset.versioning import DataRepo
    from ml.detector.checkpoint import load_checkpoint
    from ml.learn.cached_features import feature_store
    from ml.learn.gate_selection import registration_gate_images
    from ml.learn.prime import measure_judging_speed
    from tasks.learn import prediction_cache

    started = time.perf_counter()
    params = ws.load_params()
    try:
        repo = DataRepo(ws, params.workspace)
        repo.status()  # read-only
        path, champion = find_champion(ws, params)
        model = load_checkpoint(path)
        loaded = time.perf_counter()
        load_checkpoint(path)  # a judgement loads two models, at this second load's speed
        load_s = time.perf_counter() - loaded
        manifest = repo.manifest()
        gate = registration_gate_images(manifest, model.classes, params.learn.old_eval_max_images,
                                        params.learn.unknown_eval_max_images)  # as priming chose
        judge_s = measure_judging_speed(
            model, manifest, gate, ws.data_dir, params.evaluate,
            prediction_cache(ws, champion["model"], champion["version"]),
            feature_store(model, params.learn, ws.feature_cache_dir), ws.state_dir, load_s)
    except Exception as err:  # noqa: BLE001 - the first request meets (and reports) the problem
        return f"not warmed up: {' '.join(str(err).split())[:120]}"
    return (f"warmed up on {champion['model']} v{champion['version']} in "
            f"{time.perf_counter() - started:.1f} s (a judgement of {len(gate)} gate images: "
            f"{judge_s:.1f} s)")


def _interrupt(signum, frame) -> None:
    raise KeyboardInterrupt


# -------------------------------------------------------------------------- the door
class RequestDoor(socketserver.ThreadingTCPServer):
    """The worker's loopback socket for ``objreg learn`` (:mod:`flows.app.worker_client`): each
    connection, in a thread of its own, is one request, submitted as :func:`learn_request`'s
    run and followed to its end."""

    daemon_threads = True  # a client that hangs up leaves nothing to join at shutdown
    allow_reuse_address = True

    def __init__(self, api_url: str, started_at: float) -> None:
        super().__init__(("127.0.0.1", 0), _RequestHandler)
        self.api_url = api_url
        self.token = secrets.token_hex(16)
        self.record = {"pid": os.getpid(), "started_at": started_at}  # what :func:`_wait` needs

    @property
    def port(self) -> int:
        return int(self.server_address[1])


class _RequestHandler(socketserver.BaseRequestHandler):
    """One connection: read the request, answer with its events (see the client's module)."""

    def handle(self) -> None:
        from prefect.settings import PREFECT_API_URL, temporary_settings

        from flows.app.runtime import one_line

        door: RequestDoor = self.server  # type: ignore[assignment]
        send = _Sender(self.request)
        arguments, submitted_at = self._read(door.token)
        if arguments is None:
            send(event="refused", error="the warm worker refused the request (wrong token or "
                 "an unreadable message)")
            return
        with temporary_settings({PREFECT_API_URL: door.api_url}):  # settings are per thread
            try:
                future = learn_request.delay(request=arguments, submitted_at=submitted_at)
                with _forwarded_lines(str(future.task_run_id), send):
                    _wait(door.record, future.task_run_id, None,
                          lambda place: send(event="place", place=place))
            except Exception as err:  # noqa: BLE001 - the client gets the one line
                send(event="failed", error=one_line(err))
                return
        send(event="done")

    def _read(self, token: str) -> tuple[dict[str, Any] | None, float | None]:
        """The request's arguments and sending time, or (None, None) when it is not one."""
        with self.request.makefile("rb") as stream:
            line = stream.readline(MAX_MESSAGE)
        try:
            message = json.loads(line)
            arguments = dict(message["request"])
            submitted_at = float(message.get("submitted_at") or 0.0) or None
            trusted = hmac.compare_digest(str(message.get("token", "")), token)
        except (ValueError, KeyError, TypeError):
            return None, None
        return (arguments, submitted_at) if trusted else (None, None)


class _Sender:
    """Writes events to one client from any thread; a client that hung up is no longer written
    to (its registration goes on: the operator's Ctrl-C does not cancel a registration)."""

    def __init__(self, conn) -> None:
        self.conn = conn
        self.lock = threading.Lock()
        self.open = True

    def __call__(self, **event: Any) -> None:
        data = json.dumps(event, default=str).encode() + b"\n"
        with self.lock:
            if not self.open:
                return
            try:
                self.conn.sendall(data)
            except OSError:
                self.open = False


@contextmanager
def _forwarded_lines(task_run_id: str, send: Callable[..., None]) -> Iterator[None]:
    """While in the block, the lines the learn-object flow logs (its stages as they go, its
    warnings, the flow run's page) are sent as ``line`` events, when they come from request
    ``task_run_id``. A flow run inside a task logs its prints through the task's logger."""
    handler = _LineForwarder(task_run_id, send)
    loggers = [logging.getLogger(name) for name in ("prefect.flow_runs", "prefect.task_runs")]
    for logger in loggers:
        logger.addHandler(handler)
    try:
        yield
    finally:
        for logger in loggers:
            logger.removeHandler(handler)


class _LineForwarder(logging.Handler):
    def __init__(self, task_run_id: str, send: Callable[..., None]) -> None:
        super().__init__(logging.INFO)
        self.task_run_id, self.send = task_run_id, send

    def emit(self, record: logging.LogRecord) -> None:
        if _running_request != self.task_run_id or record.module == "task_engine":
            return  # another request's, or a task's "Finished in state Completed()"
        self.send(event="line", text=record.getMessage(), level=record.levelname)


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
