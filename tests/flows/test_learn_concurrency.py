"""Registrations at the same moment: a CLI run beside a served deployment run, and ten queued.

Both ways queue on the workspace's registration lock (the deployment also has concurrency
limit 1): each learns on top of the one before, and none is lost.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest

from flows.learn_object import learn_object
from ml.dataset.versioning import DataRepo
from ml.detector.checkpoint import load_checkpoint
from ml.registry import resolve_checkpoint
from ml.sim import KNOWN_KINDS
from ml.tracking import connect, list_versions
from ml.workspace import Workspace
from tests.flows.learning import make_captures, set_params

pytestmark = pytest.mark.slow
OBJREG = str(Path(sys.executable).with_name("objreg"))
# a step or two, the new rows left random (no imprinting's looks): these tests are about the queue
QUICK = {"learn": {"max_train_s": 0.5, "new_class_init": "random"},
         # Two registrations at once on the shared test server, beside another xdist worker:
         # its sqlite can answer 503 for a few seconds, which the template's one retry (2 s)
         # did not outlast on a fresh-clone CI run (2026-12-18). Four retries wait up to 30 s.
         "workspace": {"service_retries": 4}}


def _outcome(workspace: Path, labels: list[str], registrations: int) -> None:
    """The data holds one session per label, the registry one version each, the champion all."""
    ws = Workspace(workspace)
    params = ws.load_params()
    repo = DataRepo(ws, params.workspace)
    assert set(labels) <= set(repo.classes().names)
    sessions = set(repo.manifest()["session"])
    assert sorted(s.rsplit("-", 1)[0] for s in sessions if s.rsplit("-", 1)[0] in labels) == sorted(labels)
    assert repo.status().clean
    client = connect(ws.mlflow_tracking_uri(params))
    versions = list_versions(client, params.detector_model)
    assert len(versions) == 1 + registrations
    last, _ = resolve_checkpoint("champion", ws, client, params.detector_model)
    assert set(labels) <= set(load_checkpoint(last).classes), \
        [f"v{v.version} {list(v.aliases)}: {v.tags.get('gate')}" for v in versions]


def _wait_for_deployment(name: str, timeout: float = 120.0) -> None:
    from prefect.client.orchestration import get_client

    deadline = time.time() + timeout
    with get_client(sync_client=True) as client:
        while time.time() < deadline:
            try:
                client.read_deployment_by_name(name)
                return
            except Exception:  # noqa: BLE001 - not registered yet
                time.sleep(0.5)
    raise AssertionError(f"deployment {name} was not served within {timeout:g} s")


def test_a_cli_run_and_a_deployment_run_at_once_both_register(trained, tmp_path, prefect_api_url):
    from prefect.client.orchestration import get_client
    from prefect.deployments import run_deployment

    set_params(trained, QUICK)
    env = {**os.environ, "OBJREG_WORKSPACE": str(trained), "PREFECT_API_URL": prefect_api_url}
    serving = subprocess.Popen([OBJREG, "serve", "-w", str(trained)], env=env,
                               stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    try:
        _wait_for_deployment("learn-object/learn-object")
        kiwi = make_captures(trained, tmp_path / "kiwi", kind="kiwi", seed=1)
        pear = make_captures(trained, tmp_path / "pear", kind="pear", seed=2)
        cli = subprocess.Popen([OBJREG, "learn", "--label", "kiwi", "--captures", str(kiwi / "front"),
                                "--captures-back", str(kiwi / "back")], env=env,
                               stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
        run = run_deployment("learn-object/learn-object", timeout=0, parameters={
            "label": "pear", "captures": str(pear / "front"), "captures_back": str(pear / "back")})
        out = cli.communicate(timeout=600)[0]
        with get_client(sync_client=True) as client:
            deadline = time.time() + 600
            while not (state := client.read_flow_run(run.id).state).is_final() and time.time() < deadline:
                time.sleep(1)
    finally:
        serving.terminate()
        serving.wait(60)
    assert cli.returncode == 0, out[-3000:]
    assert state.is_completed(), f"the deployment run ended {state.type}: {state.message}"
    _outcome(trained, ["kiwi", "pear"], 2)
    # The served run's budget counted from when it was due: polling and process start included.
    summary = max((trained / ".objreg" / "runs").glob("learn-pear-*/summary.json"),
                  key=lambda p: p.stat().st_mtime)
    assert json.loads(summary.read_text())["stages_s"]["startup"] > 0


def test_ten_registrations_queued_at_once_all_complete_and_none_is_lost(trained, tmp_path):
    """Ten labels at the same moment, and one of them sent twice (two trainers that picked up
    the same request): the ten register, and the twin that came second is refused."""
    set_params(trained, QUICK)
    labels = [f"part{i}" for i in range(10)]
    captures = {label: make_captures(trained, tmp_path / label, kind=KNOWN_KINDS[i], seed=20 + i)
                for i, label in enumerate(labels)}
    requests = [*labels, "part0"]
    results: dict[int, object] = {}
    start = threading.Barrier(len(requests))

    def register(index: int, label: str) -> None:
        start.wait()  # all eleven ask at the same moment
        try:
            results[index] = learn_object(workspace=str(trained), label=label,
                                          captures=str(captures[label] / "front"),
                                          captures_back=str(captures[label] / "back"))
        except Exception as err:  # noqa: BLE001 - kept: each failure must say why
            results[index] = err

    threads = [threading.Thread(target=register, args=pair) for pair in enumerate(requests)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join(900)
    assert sorted(results) == list(range(len(requests)))  # every request answered
    failed = {requests[k]: v for k, v in results.items() if isinstance(v, Exception)}
    assert list(failed) == ["part0"] and "already a class" in str(failed["part0"]), failed
    waits = sorted(info["stages_s"]["queued"] for info in results.values() if isinstance(info, dict))
    assert waits[0] < 5 < waits[-1]  # one went first, the rest waited their turn
    _outcome(trained, labels, 10)
