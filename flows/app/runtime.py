"""Process environment for a workspace, applied before Prefect or MLflow is imported.

Prefect reads ``PREFECT_HOME`` and friends when it is first imported, so the CLI calls
:func:`activate` first and imports the flow modules afterwards.
"""

from __future__ import annotations

import atexit
import contextlib
import importlib.util
import logging
import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass
from pathlib import Path
from typing import Any, NoReturn

import yaml

from ml.config import Params
from ml.learn.request import LearnRequest
from ml.workspace import PARAMS_FILE, Workspace, WorkspaceError, find_workspace


def environment(ws: Workspace, params: Params) -> dict[str, str]:
    """The variables that point Prefect, MLflow and DVC at this workspace and keep them offline."""
    env = {
        "OBJREG_WORKSPACE": str(ws.root),
        "PREFECT_HOME": str(ws.prefect_home(params)),
        "PREFECT_SERVER_ANALYTICS_ENABLED": "false",
        # The first start migrates a new database: on a busy 2-core box that exceeds the 20 s
        # default, and the command would fail before doing anything.
        "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS": os.environ.get(
            "PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120"),
        "PREFECT_LOGGING_EXTRA_LOGGERS": "ml",
        # A warm worker's task run logs outside any flow run; those lines stay on its console.
        "PREFECT_LOGGING_TO_API_WHEN_MISSING_FLOW": "ignore",
        # The temporary server logs a traceback when it is stopped with events still queued
        # (task_run_recorder, "Error flushing"); its clients report whatever really failed.
        "PREFECT_SERVER_LOGGING_LEVEL": os.environ.get(
            "PREFECT_SERVER_LOGGING_LEVEL", "WARNING" if os.environ.get("OBJREG_DEBUG") else "CRITICAL"),
        # Servers objreg starts listen on loopback unless configured otherwise.
        "PREFECT_SERVER_API_HOST": os.environ.get("PREFECT_SERVER_API_HOST", "127.0.0.1"),
        # Bounded retries: an unreachable server fails the command in seconds, not minutes.
        "MLFLOW_HTTP_REQUEST_MAX_RETRIES": str(params.workspace.service_retries),
        "MLFLOW_HTTP_REQUEST_BACKOFF_FACTOR": "1",
        "MLFLOW_HTTP_REQUEST_TIMEOUT": str(params.workspace.service_timeout_s),
        "PREFECT_CLIENT_MAX_RETRIES": str(params.workspace.service_retries),
        "MLFLOW_DISABLE_TELEMETRY": "true",
        "MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR": "false",
        "DO_NOT_TRACK": "1",
        "DVC_NO_ANALYTICS": "1",
        "GIT_TERMINAL_PROMPT": "0",
    }
    if params.workspace.prefect_api_url and not os.environ.get("PREFECT_API_URL"):
        env["PREFECT_API_URL"] = params.workspace.prefect_api_url
    return env


def activate(workspace: str | Path | None, *, runs_flows: bool = True) -> tuple[Workspace, Params]:
    """Find the workspace, load its params and export its environment into this process.

    ``runs_flows``: the command will run a Prefect flow, so Prefect is imported now and its console
    keeps one line per failure (:func:`quiet_console_tracebacks`). Commands that run no flow
    (detect, evaluate, models, rollback) pass False and skip Prefect's ~2 s import."""
    ws = find_workspace(workspace)
    params = ws.load_params()
    os.environ.update(environment(ws, params))
    if runs_flows:
        quiet_console_tracebacks()
    return ws, params


def require_lasting_prefect_server(what: str) -> None:
    """RuntimeError naming ``what`` unless a Prefect server is configured: deployments and
    their workers need one that outlasts this command (a temporary one is gone when it ends).
    Cheap: the CLI calls it before importing the flows."""
    if not os.environ.get("PREFECT_API_URL"):
        raise RuntimeError(f"{what} needs a Prefect server: set workspace.prefect_api_url "
                           "(or PREFECT_API_URL)")


def process_started_at() -> float:
    """Epoch seconds when this process started (interpreter start-up and imports included)."""
    import psutil

    return psutil.Process().create_time()


class TemporaryPrefectServer:
    """This command's own temporary Prefect server, started the way Prefect's ephemeral mode
    starts one (``SubprocessASGIServer``: uvicorn on the server's app factory, UI off), but
    without importing the server into this process: that import costs ~4 s and 1,100 modules,
    which the server process does anyway, and there it runs on the other core while this process
    imports torch. Stopped when the process exits (after Prefect's own exit handlers have sent
    their last events to it)."""

    running: list[TemporaryPrefectServer] = []  # stopped by exit_skipping_prefect_teardown too

    def __init__(self) -> None:
        self.port = _free_port()
        self.process = self._launch()
        TemporaryPrefectServer.running.append(self)
        atexit.register(self.stop)

    @property
    def api_url(self) -> str:
        return f"http://127.0.0.1:{self.port}/api"

    def _launch(self) -> subprocess.Popen:
        site = Path(importlib.util.find_spec("prefect").origin).parent.parent  # not imported: seconds
        ephemeral = {"PREFECT_UI_ENABLED": "0", "PREFECT__SERVER_EPHEMERAL": "1",
                     "PREFECT__SERVER_FINAL": "1"}  # as SubprocessASGIServer sets them
        return subprocess.Popen(
            [sys.executable, "-m", "uvicorn", "--app-dir", str(site), "--factory",
             "prefect.server.api.server:create_app", "--host", "127.0.0.1", "--port", str(self.port),
             "--log-level", "error", "--lifespan", "on"],
            env={**os.environ, **ephemeral})

    def wait_until_up(self, timeout_s: float) -> None:
        """Return once the API answers; RuntimeError if it does not within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            if self.process.poll() == 3:  # uvicorn: the port was taken meanwhile
                self.port = _free_port()
                self.process = self._launch()
            elif self.process.poll() is not None:
                break
            try:
                with urllib.request.urlopen(f"{self.api_url}/health", timeout=2) as reply:
                    if reply.status == 200:
                        return
            except OSError:
                pass
            time.sleep(0.1)
        code = self.process.poll()
        self.stop()
        raise RuntimeError(f"the temporary Prefect server did not start within {timeout_s:g} s"
                           + (f" (it exited with code {code})" if code is not None else ""))

    def stop(self) -> None:
        if self.process.poll() is None:
            self.process.terminate()
            try:
                self.process.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.process.kill()


def _free_port() -> int:
    with socket.socket() as probe:
        probe.bind(("127.0.0.1", 0))
        return probe.getsockname()[1]


@dataclass(frozen=True)
class LearnOutcome:
    """A cold ``objreg learn``: the registration's summary, and ``unrecorded``, the one-line error
    of a Prefect API that went away after the registration had completed (None when the flow run
    ended normally). The caller then leaves with :func:`exit_skipping_prefect_teardown`."""

    info: dict[str, Any]
    unrecorded: str | None = None


def learn_cold(request: LearnRequest) -> LearnOutcome:
    """Run ``request`` in this process: without ``PREFECT_API_URL``, a temporary Prefect server
    starts in a process of its own while Prefect is imported here (its console quietened:
    :func:`quiet_console_tracebacks`), the request checked (a bad one fails here, before any
    flow run) and the flow imported."""
    server = None if os.environ.get("PREFECT_API_URL") else TemporaryPrefectServer()
    quiet_console_tracebacks()
    from flows.learn_request import check_request, completed_registration

    stored = check_request(request)
    from prefect.settings import PREFECT_API_URL, temporary_settings

    from flows.learn_object import learn_object

    if server is not None:
        server.wait_until_up(float(os.environ.get("PREFECT_SERVER_EPHEMERAL_STARTUP_TIMEOUT_SECONDS", "120")))
    started = time.time()
    api = temporary_settings({PREFECT_API_URL: server.api_url}) if server else contextlib.nullcontext()
    try:
        with api:
            return LearnOutcome(learn_object(**request.arguments()))
    except Exception as error:
        info = completed_registration(request, stored, started)
        if info is None:
            raise
        return LearnOutcome(info, one_line(error))


def one_line(error: BaseException) -> str:
    """The first line of ``error``'s message (its type's name when it has none)."""
    text = str(error).strip() or type(error).__name__
    return text.splitlines()[0]


def exit_skipping_prefect_teardown(code: int = 0) -> NoReturn:
    """Leave now, output flushed. After the Prefect API went away, Prefect would retry each queued
    event and log against it, one reconnect cycle each (minutes), before the process could end;
    everything of objreg's is written already."""
    for server in TemporaryPrefectServer.running:  # os._exit runs no atexit handler
        server.stop()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


class _NoTracebackFormatter(logging.Formatter):
    """Wraps a formatter; tracebacks become one line on the console (the Prefect UI keeps them)."""

    def __init__(self, inner: logging.Formatter) -> None:
        super().__init__()
        self.inner = inner

    def format(self, record: logging.LogRecord) -> str:
        saved = record.exc_info, record.exc_text, record.stack_info
        record.exc_info, record.exc_text, record.stack_info = None, None, None
        try:
            return self.inner.format(record)
        finally:
            record.exc_info, record.exc_text, record.stack_info = saved


def quiet_console_tracebacks() -> None:
    """Keep Prefect's console logs to one line per failure, so the CLI's error line stands out.

    Call after Prefect is imported (it configures logging on import). Set OBJREG_DEBUG=1 to keep
    the tracebacks.
    """
    if os.environ.get("OBJREG_DEBUG"):
        return
    from prefect import flow  # noqa: F401  - logging is configured on import

    seen: set[int] = set()
    for name in ("prefect", "prefect.flow_runs", "prefect.task_runs", ""):
        for handler in logging.getLogger(name).handlers:
            if type(handler).__name__ != "PrefectConsoleHandler" or id(handler) in seen:
                continue
            seen.add(id(handler))
            if not isinstance(handler.formatter, _NoTracebackFormatter):
                handler.setFormatter(_NoTracebackFormatter(handler.formatter or logging.Formatter()))


PARAMS_HEADER = "# objreg parameters: one section per flow/stage. See README.md, section Parameters.\n"


def prepare_folder(path: Path | None) -> Path:
    """The workspace root for ``init``/``demo``: ``path``, else the current workspace, else cwd.

    A folder without ``params.yaml`` gets one holding the defaults.
    """
    if path is None:
        try:
            return find_workspace().root
        except WorkspaceError:
            path = Path.cwd()
    root = Path(path).expanduser().resolve()
    if root.exists() and not root.is_dir():
        raise NotADirectoryError(f"{root}: not a folder")
    root.mkdir(parents=True, exist_ok=True)
    params_file = root / PARAMS_FILE
    if not params_file.exists():
        text = yaml.safe_dump(Params().model_dump(), sort_keys=False)
        params_file.write_text(PARAMS_HEADER + text, encoding="utf-8")
    return root


DEMO_FOLDER = Path(".objreg") / "demo"  # under the workspace (or folder) objreg demo runs from
DEMO_MARKER = ".objreg-demo"  # in a folder objreg demo made: the next demo may clear it


def prepare_demo_folder(path: Path | None) -> Path:
    """The demo's own workspace: ``path``, else ``.objreg/demo/`` under the current workspace
    (else the current folder), so that the demo never commits into the checkout it runs from.

    Each demo starts afresh: a folder an earlier demo made is emptied (its ``params.yaml``
    kept); any other non-empty folder is refused. A new demo folder takes the enclosing
    workspace's ``params.yaml`` (the source checkout's are the defaults), else the defaults.
    """
    try:
        here = find_workspace()
    except WorkspaceError:
        here = None
    if path is None:
        if here is not None and (here.root / DEMO_MARKER).is_file():
            path = here.root  # run from inside a demo workspace: that one again
        else:
            path = (here.root if here else Path.cwd()) / DEMO_FOLDER
    root = Path(path).expanduser().resolve()
    if root.exists() and not root.is_dir():
        raise NotADirectoryError(f"{root}: not a folder")
    if root.is_dir() and any(root.iterdir()):
        if not (root / DEMO_MARKER).is_file():
            raise WorkspaceError(f"{root}: not empty and not made by objreg demo; give the demo "
                                 "a new or empty folder")
        for child in root.iterdir():
            if child.name not in (PARAMS_FILE, DEMO_MARKER):
                shutil.rmtree(child) if child.is_dir() and not child.is_symlink() else child.unlink()
    root.mkdir(parents=True, exist_ok=True)
    (root / DEMO_MARKER).write_text("made by `objreg demo`; the next demo here empties this "
                                    "folder\n", encoding="utf-8")
    source = here.params_file if here is not None and here.root != root else None
    if not (root / PARAMS_FILE).exists() and source is not None and source.is_file():
        shutil.copyfile(source, root / PARAMS_FILE)
    return prepare_folder(root)
