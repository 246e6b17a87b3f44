"""``objreg worker``: registrations run warm in one long-lived process, and follow the registry."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flows.app.worker import learn_request, queue_place, read_record
from ml.dataset.versioning import DataRepo
from ml.learn.budget import JUDGE_SPEED_FILE
from ml.learn.request import LearnRequest
from ml.workspace import Workspace
from tests.flows.app.test_cli import OBJREG, REPO, _error_line, objreg
from tests.flows.learning import data_state, make_captures, set_params

pytestmark = pytest.mark.slow


def _start_worker(ws: Path, api_url: str, log: Path) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO), "PREFECT_API_URL": api_url,
           "OBJREG_NO_PROGRESS": "1"}
    env.pop("OBJREG_WORKSPACE", None)
    worker = subprocess.Popen([*OBJREG, "worker", "-w", str(ws)], stdout=log.open("w"),
                              stderr=subprocess.STDOUT, env=env)
    deadline = time.monotonic() + 180
    while read_record(Workspace(ws)) is None:
        assert worker.poll() is None, log.read_text()
        assert time.monotonic() < deadline, log.read_text()
        time.sleep(0.5)
    return worker


def _summary(ws: Path, label: str) -> dict:
    [path] = (ws / ".objreg" / "runs").glob(f"learn-{label}-*/summary.json")
    return json.loads(path.read_text())


def _summary_champion(ws: Path, label: str) -> str:
    return str(_summary(ws, label)["champion"]["version"])


def _learn_args(captures: Path, label: str) -> list[str]:
    return ["learn", "-l", label, "--captures", str(captures / "front"), "--captures-back",
            str(captures / "back")]


def _learn_until_it_trains(ws: Path, captures: Path, label: str) -> subprocess.Popen:
    """``objreg learn`` of ``label`` in the background, returned once its training started."""
    env = {**os.environ, "OBJREG_NO_PROGRESS": "1", "PYTHONPATH": str(REPO)}
    env.pop("OBJREG_WORKSPACE", None)
    request = subprocess.Popen([*OBJREG, *_learn_args(captures, label)], cwd=ws, env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline = time.monotonic() + 240
    while not list((ws / ".objreg" / "runs").glob(f"learn-{label}-*/train")):
        assert request.poll() is None and time.monotonic() < deadline, request.communicate()
        time.sleep(0.2)
    return request


def test_learn_runs_warm_in_the_worker_and_follows_a_rollback(trained, tmp_path, prefect_api_url):
    """Two requests at once queue at the worker (the second says its place), then a rollback
    made elsewhere is followed by the next request."""
    log = tmp_path / "worker.log"
    set_params(trained, {"learn": {"warm_time_budget_s": 500.0}})  # the cold budget stays 600
    speed = Workspace(trained).state_dir / JUDGE_SPEED_FILE
    speed.unlink(missing_ok=True)  # priming's judging speed: the worker measures its own
    worker = _start_worker(trained, prefect_api_url, log)
    try:
        assert read_record(Workspace(trained))["pid"] == worker.pid
        assert json.loads(speed.read_text())["judge_s_per_image"] > 0  # before any request
        kiwi, plum = (make_captures(trained, tmp_path / k, k, seed=s) for k, s in (("kiwi", 7), ("plum", 8)))
        first = _learn_until_it_trains(trained, kiwi, "kiwi")
        second = objreg(*_learn_args(plum, "plum"), cwd=trained)  # sent while kiwi trains
        done_stdout, done_stderr = first.communicate(timeout=300)
        assert first.returncode == 0, done_stderr
        assert f"ran warm (worker pid {worker.pid})" in done_stdout
        assert "train done in" in done_stderr and "judge done in" in done_stderr  # its stages, live
        assert "objreg-detector v2 is champion" in done_stdout
        assert "learn-kiwi" in log.read_text()  # the flow ran in the worker's process
        # the first-call costs (MLflow's store, the champion's checkpoint, DVC) paid at its start
        assert "warmed up on objreg-detector v1" in log.read_text()
        assert _summary_champion(trained, "kiwi") == "1"
        assert _summary(trained, "kiwi")["time_budget_s"] == 500.0  # the warm budget
        assert second.returncode == 0, second.stderr
        assert ("the warm worker is busy: queued behind the running registration (place 1 in the "
                "queue)") in second.stderr
        assert _summary_champion(trained, "plum") == "2"  # learned on top of kiwi's model
        assert _summary(trained, "plum")["stages_s"]["queued"] > 0

        # a rollback made elsewhere is followed: the next request grows v1 again, not v3
        assert objreg("rollback", "--to", "1", cwd=trained).returncode == 0
        pear = make_captures(trained, tmp_path / "pear", "pear", seed=9)
        again = objreg(*_learn_args(pear, "pear"), cwd=trained)
        assert again.returncode == 0, again.stderr
        assert _summary_champion(trained, "pear") == "1"

        # a bad request is still refused here, in one line, before the worker sees it
        before = data_state(trained)
        bad = objreg("learn", "-l", "fig", "--captures", str(tmp_path / "nowhere"), cwd=trained)
        assert bad.returncode == 1 and "no such folder" in _error_line(bad)
        assert data_state(trained) == before
    finally:
        worker.send_signal(signal.SIGTERM)
        worker.wait(timeout=60)
    assert not (trained / ".objreg" / "worker.json").exists()


def test_a_worker_killed_mid_request_leaves_whole_data_and_the_champion(trained, tmp_path,
                                                                          prefect_api_url):
    """SIGKILL while the registration trains: the client says so in one line, the data is at
    the old or the new version, the champion stays, and the same request then completes."""
    from ml.tracking import CHAMPION, connect, get_version

    ws = Workspace(trained)
    params = ws.load_params()
    client = connect(ws.mlflow_tracking_uri(params))
    name = params.detector_model
    champion = get_version(client, name, CHAMPION).version
    versions_before = data_state(trained)[0]
    worker = _start_worker(trained, prefect_api_url, tmp_path / "worker.log")
    kiwi = make_captures(trained, tmp_path / "kiwi", "kiwi")
    try:
        request = _learn_until_it_trains(trained, kiwi, "kiwi")
    finally:
        worker.kill()
        worker.wait(timeout=30)
    _, stderr = request.communicate(timeout=120)
    assert request.returncode == 1
    errors = [ln for ln in stderr.splitlines() if ln.startswith("error: ")]
    assert len(errors) == 1 and "stopped during the registration" in errors[0], stderr
    assert get_version(client, name, CHAMPION).version == champion
    version, status = data_state(trained)
    assert status == "" and version is not None  # committed: the old version or the new one
    if version != versions_before:
        assert "kiwi" in DataRepo(ws, params.workspace).classes().names

    # the killed worker's record stays; its pid taken by a live process, nothing on its port
    record = json.loads((trained / ".objreg" / "worker.json").read_text())
    (trained / ".objreg" / "worker.json").write_text(json.dumps({**record, "pid": os.getpid()}))
    again = objreg(*_learn_args(kiwi, "kiwi"), cwd=trained)  # a stale record: this one runs cold
    assert again.returncode == 0, again.stderr
    assert "the warm worker's record is stale" in again.stderr
    assert "ran cold (no warm worker" in again.stdout
    assert "kiwi" in DataRepo(ws, params.workspace).classes().names


# The race of a warm worker's first request, made certain: the global loop is busy (the task
# worker submitting the run it just received) when the request thread's first event comes.
FIRST_EVENTS = """
import sys, time
from prefect._internal.concurrency.api import create_call, from_sync
from prefect.events.worker import EventsWorker
from prefect.settings import PREFECT_API_URL, temporary_settings
from flows.app.worker import start_prefect_emitters

with temporary_settings({PREFECT_API_URL: sys.argv[1]}):
    if sys.argv[2] == "started":
        start_prefect_emitters()

    def task_worker_receives_the_run():
        time.sleep(0.5)
        EventsWorker.instance()

    from_sync.call_soon_in_loop_thread(create_call(task_worker_receives_the_run))
    time.sleep(0.1)
    EventsWorker.instance()
print("both emitted", flush=True)
"""


def _first_events(api_url: str, mode: str, timeout_s: float) -> str | None:
    """The script's output, or None when it was still waiting after ``timeout_s``."""
    try:
        return subprocess.run([sys.executable, "-c", FIRST_EVENTS, api_url, mode], cwd=REPO,
                              capture_output=True, text=True, timeout=timeout_s).stdout
    except subprocess.TimeoutExpired:
        return None


def test_emitters_started_first_keep_the_first_request_from_deadlocking(prefect_api_url):
    """Without ``start_prefect_emitters`` Prefect deadlocks (when it no longer does, the call can
    go); with it both events go out."""
    assert _first_events(prefect_api_url, "lazy", timeout_s=8) is None
    assert "both emitted" in (_first_events(prefect_api_url, "started", timeout_s=90) or "")


def test_a_waiting_request_knows_its_place_in_the_worker_queue(prefect_api):
    """Requests sent to a busy worker count the running one and those sent before them; a run
    left "Running" by a worker that died before this one started is not counted."""
    from prefect.client.orchestration import get_client
    from prefect.states import Completed, Running

    arguments = LearnRequest(workspace="/nowhere", label="kiwi").arguments()
    with get_client(sync_client=True) as client:
        dead_workers_run = learn_request.delay(request=arguments).task_run_id
        client.set_task_run_state(dead_workers_run, Running(), force=True)
        time.sleep(0.05)
        worker_started_at = time.time()
        first, second, third = (learn_request.delay(request=arguments).task_run_id for _ in range(3))

        def places() -> list[int]:
            return [queue_place(client, client.read_task_run(run), worker_started_at)
                    for run in (second, third)]

        assert queue_place(client, client.read_task_run(first), worker_started_at) == 0
        assert places() == [1, 2]
        client.set_task_run_state(first, Running(), force=True)  # the worker took the first
        assert places() == [1, 2]
        client.set_task_run_state(first, Completed(), force=True)
        assert places() == [0, 1]


class _BusyServer:
    """A Prefect client whose server answers 503 ``busy`` times, then reports the run done (a
    server busy under load cannot be made to fail on demand)."""

    def __init__(self, busy: int) -> None:
        self.busy = busy

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        return None

    def read_task_run(self, task_run_id):
        import httpx
        from prefect.states import Completed

        if self.busy > 0:
            self.busy -= 1
            request = httpx.Request("GET", "http://127.0.0.1/api/task_runs/")
            raise httpx.HTTPStatusError("503 Service Unavailable", request=request,
                                        response=httpx.Response(503, request=request))
        return type("Run", (), {"state": Completed()})()


def test_a_busy_worker_server_is_waited_for_then_given_up_on(monkeypatch):
    import prefect.client.orchestration as orchestration

    from flows.app import worker

    record = {"pid": os.getpid(), "started_at": 0.0}
    monkeypatch.setattr(orchestration, "get_client", lambda **_: _BusyServer(busy=2))
    worker._wait(record, "run-id", None, None)  # two 503s, then done: no error
    monkeypatch.setattr(orchestration, "get_client", lambda **_: _BusyServer(busy=10**6))
    monkeypatch.setattr(worker, "SERVER_PATIENCE_S", -1.0)
    with pytest.raises(worker.WorkerGone, match="Prefect server did not answer"):
        worker._wait(record, "run-id", None, None)
