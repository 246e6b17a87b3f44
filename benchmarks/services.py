"""Real servers on loopback for the benchmarks that need them: a Prefect server, ``objreg serve``
and the MLflow UI, each a child process that is stopped however the benchmark ends."""

from __future__ import annotations

import contextlib
import json
import os
import socket
import subprocess
import sys
import time
import urllib.request
from collections.abc import Iterator
from pathlib import Path
from typing import Any

OBJREG = str(Path(sys.executable).with_name("objreg"))


def free_port() -> int:
    """A TCP port on 127.0.0.1 that nothing listens on now."""
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def wait_healthy(url: str, timeout: float = 180.0) -> None:
    """Until ``url`` answers 200; RuntimeError after ``timeout`` seconds."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        try:
            with urllib.request.urlopen(url, timeout=2) as reply:
                if reply.status == 200:
                    return
        except OSError:
            time.sleep(1)
    raise RuntimeError(f"{url} did not answer in {timeout:.0f} s")


def prefect_api(api: str, path: str, body: dict[str, Any] | None = None) -> Any:
    """A Prefect REST call on the server at ``api`` (``http://host:port/api``): GET, or POST
    with ``body``."""
    data = json.dumps(body).encode() if body is not None else None
    request = urllib.request.Request(f"{api}{path}", data=data,
                                     headers={"Content-Type": "application/json"})
    with urllib.request.urlopen(request, timeout=30) as reply:
        return json.loads(reply.read())


def wait_for_deployment(api: str, name: str, ws: Path, timeout: float = 120.0) -> str:
    """The id of deployment ``name`` once ``objreg serve`` has registered it for ``ws`` (a copied
    workspace's Prefect database still holds the deployment bound to the folder it was copied
    from)."""
    deadline = time.time() + timeout
    while time.time() < deadline:
        with contextlib.suppress(OSError, ValueError):  # not up, or not registered yet
            deployment = prefect_api(api, f"/deployments/name/{name}")
            if deployment.get("parameters", {}).get("workspace") == str(ws):
                return deployment["id"]
        time.sleep(1)
    raise RuntimeError(f"`objreg serve` did not register {name} for {ws} in {timeout:.0f} s")


@contextlib.contextmanager
def child(args: list[str], env: dict[str, str], log: Path | None = None) -> Iterator[subprocess.Popen]:
    """``args`` running in the background (output to ``log``, else discarded) until the block ends."""
    out = open(log, "wb") if log else subprocess.DEVNULL  # noqa: SIM115 - closed below
    proc = subprocess.Popen(args, env=env, stdout=out, stderr=subprocess.STDOUT)
    try:
        yield proc
    finally:
        proc.terminate()
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        if log:
            out.close()


@contextlib.contextmanager
def prefect_server(env: dict[str, str], log: Path | None = None) -> Iterator[str]:
    """A Prefect server on a free loopback port, with the database under ``env``'s PREFECT_HOME;
    yields its API URL once healthy."""
    port = free_port()
    url = f"http://127.0.0.1:{port}/api"
    with child([sys.executable, "-m", "prefect", "server", "start", "--host", "127.0.0.1",
                "--port", str(port)], {**env, "PREFECT_API_URL": url}, log):
        wait_healthy(f"{url}/health")
        yield url


@contextlib.contextmanager
def mlflow_ui(tracking_uri: str, env: dict[str, str], log: Path | None = None) -> Iterator[str]:
    """The MLflow UI over ``tracking_uri`` on a free loopback port; yields its base URL once it
    answers."""
    port = free_port()
    url = f"http://127.0.0.1:{port}"
    with child([sys.executable, "-m", "mlflow", "server", "--backend-store-uri", tracking_uri,
                "--host", "127.0.0.1", "--port", str(port), "--workers", "1"], env, log):
        wait_healthy(f"{url}/health")
        yield url


def start_worker(ws: Path, log: Path, timeout: float = 300) -> subprocess.Popen:
    """``objreg worker`` on ``ws`` (its output to ``log``), once its record says it is ready."""
    from flows.app.worker_client import read_record
    from ml.workspace import Workspace

    env = {k: v for k, v in os.environ.items() if k not in ("PREFECT_API_URL", "OBJREG_WORKSPACE")}
    worker = subprocess.Popen([OBJREG, "worker", "-w", str(ws)], stdout=log.open("w"),
                              stderr=subprocess.STDOUT, env=env)
    deadline = time.monotonic() + timeout
    while read_record(Workspace(ws)) is None:
        if worker.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"objreg worker did not start: {log.read_text()[-2000:]}")
        time.sleep(0.5)
    return worker
