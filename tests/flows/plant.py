"""Helpers for the tests that run ``objreg services`` (a plant: PostgreSQL, an MLflow server and a
Prefect server on loopback) and cells' workspaces against it.

Each test file that needs the services starts its own :class:`Plant` (a module fixture), so the
files can run on different xdist workers at once; every command's output, every cell workspace
and every worker's console of that plant are kept for the password check at the file's end.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

from flows.ops.services import ServicesFolder, urls
from ml.tracking import connect
from tests.flows.learning import LEARN, OPEN_GATES, set_params

OBJREG = str(Path(sys.executable).with_name("objreg"))


def clean_env() -> dict[str, str]:
    """No Prefect or MLflow address from the test session: the workspaces name their own."""
    return {k: v for k, v in os.environ.items()
            if not k.startswith(("PREFECT_", "MLFLOW_TRACKING", "OBJREG_"))}


def objreg(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """``objreg ARGS`` as a subprocess, outside any plant."""
    return subprocess.run([OBJREG, *args], capture_output=True, text=True, timeout=timeout, env=clean_env())


@dataclass
class Plant:
    """The services in ``folder`` (``record``: their services.json) and what ran against them."""

    folder: Path
    record: dict
    console: list[str] = field(default_factory=list)  # every command's output
    cells: list[Path] = field(default_factory=list)  # every cell workspace made
    worker_logs: list[Path] = field(default_factory=list)  # every process worker's console

    @classmethod
    def up(cls, folder: Path) -> Plant:
        done = objreg("services", "up", "--dir", str(folder))
        assert done.returncode == 0, done.stdout + done.stderr
        plant = cls(folder, json.loads((folder / "services.json").read_text()))
        plant.console.append(done.stdout + done.stderr)
        return plant

    @property
    def mlflow_uri(self) -> str:
        return urls(self.record)["MLFLOW_TRACKING_URI"]

    @property
    def prefect_api(self) -> str:
        return urls(self.record)["PREFECT_API_URL"]

    def objreg(self, *args: str, timeout: float = 300) -> subprocess.CompletedProcess:
        done = objreg(*args, timeout=timeout)
        self.console.append(done.stdout + done.stderr)
        return done

    def at_once(self, *commands: list[str]) -> list[subprocess.CompletedProcess]:
        """The ``objreg`` commands started together; their results once all have ended."""
        procs = [subprocess.Popen([OBJREG, *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                  text=True, env=clean_env()) for args in commands]
        done = []
        for args, proc in zip(commands, procs, strict=True):
            output, _ = proc.communicate(timeout=600)
            self.console.append(output)
            done.append(subprocess.CompletedProcess(args, proc.returncode, output, ""))
        return done

    def cell(self, template: Path, root: Path, cell: str, own_model: bool, dvc_remote: Path | None = None,
             model: str = "objreg-detector") -> Path:
        """A copy of the initialised ``template`` at ``root``: cell ``cell`` of this plant."""
        shutil.copytree(template, root, symlinks=True)
        remote = {"dvc_remote": str(dvc_remote)} if dvc_remote else {}
        set_params(root, {**LEARN, **OPEN_GATES,
                          "workspace": {"cell": cell, "mlflow_tracking_uri": self.mlflow_uri,
                                        "prefect_api_url": self.prefect_api, "service_retries": 4, **remote},
                          "registry": {**OPEN_GATES["registry"], "model_per_cell": own_model,
                                       "detector_model_name": model}})
        self.cells.append(root)
        return root

    def worker(self, log: Path, queue: str = "a", pool: str = "cells") -> subprocess.Popen:
        """``prefect worker start`` for a cell's queue (cell a's by default), in a process group of
        its own."""
        env = {**clean_env(), "PREFECT_API_URL": self.prefect_api}
        self.worker_logs.append(log)
        with log.open("w") as out:
            return subprocess.Popen([str(Path(sys.executable).with_name("prefect")), "worker", "start",
                                     "--pool", pool, "--work-queue", queue, "--prefetch-seconds", "5"],
                                    stdout=out, stderr=subprocess.STDOUT, env=env, start_new_session=True)

    def assert_password_nowhere(self, cells: int, worker_logs: int) -> None:
        """The database password is in no command's output, no file of the services folder but its
        credentials, no file of the ``cells`` cell workspaces, no worker console and no MLflow
        param or tag."""
        password = ServicesFolder(self.folder).pgpass.read_text().strip().rsplit(":", 1)[1]
        assert len(password) >= 24
        assert not [text for text in self.console if password in text]
        secret = ServicesFolder(self.folder).pgpass.parent
        holders = [path for path in self.folder.rglob("*") if path.is_file() and secret not in path.parents
                   and password.encode() in path.read_bytes()]
        assert holders == []
        assert len(self.cells) == cells and len(self.worker_logs) == worker_logs  # all made here
        holders = [path for cell in self.cells for path in cell.rglob("*")
                   if path.is_file() and not path.is_symlink() and password.encode() in path.read_bytes()]
        holders += [log for log in self.worker_logs if password in log.read_text()]
        assert holders == []  # the cells' workspaces: params, logs, Prefect and DVC state
        client = connect(self.mlflow_uri)
        experiments = [e.experiment_id for e in client.search_experiments()]
        for run in client.search_runs(experiments, max_results=500):
            assert password not in json.dumps({**run.data.params, **run.data.tags})


def prefect_flow_runs(api_url: str) -> list[dict]:
    request = urllib.request.Request(f"{api_url}/flow_runs/filter", data=b'{"limit": 200}',
                                     headers={"Content-Type": "application/json"}, method="POST")
    with urllib.request.urlopen(request, timeout=10) as reply:
        return json.loads(reply.read())


def flow_run(api_url: str, deployment: str, parameters: dict) -> str:
    """A new run of ``deployment`` ("flow/deployment") with ``parameters``; its id."""
    with urllib.request.urlopen(f"{api_url}/deployments/name/{deployment}", timeout=10) as reply:
        deployment_id = json.loads(reply.read())["id"]
    body = json.dumps({"parameters": parameters}).encode()
    request = urllib.request.Request(f"{api_url}/deployments/{deployment_id}/create_flow_run", data=body,
                                     headers={"Content-Type": "application/json"}, method="POST")
    with urllib.request.urlopen(request, timeout=10) as reply:
        return json.loads(reply.read())["id"]


def flow_run_record(api_url: str, flow_run_id: str) -> dict:
    with urllib.request.urlopen(f"{api_url}/flow_runs/{flow_run_id}", timeout=10) as reply:
        return json.loads(reply.read())


def state(api_url: str, flow_run_id: str) -> str:
    return flow_run_record(api_url, flow_run_id)["state_type"]


def kill_with_children(proc: subprocess.Popen) -> None:
    """SIGKILL ``proc`` and every process under it (a worker starts each flow run in a process
    group of its own, which a signal to the worker's group would miss)."""
    import psutil

    family = [*psutil.Process(proc.pid).children(recursive=True), psutil.Process(proc.pid)]
    for member in family:
        member.kill()
    psutil.wait_procs(family, timeout=30)
    proc.wait()


def last_commit(ws: Path) -> str:
    return subprocess.run(["git", "log", "-1", "--format=%s"], cwd=ws, capture_output=True, text=True).stdout


def wait(condition, timeout_s: float, what: str) -> None:
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() > deadline:
            raise AssertionError(f"waited {timeout_s:g} s for {what}")
        time.sleep(0.2)
