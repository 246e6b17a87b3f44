"""The workspace environment keeps the servers objreg starts on loopback."""

from __future__ import annotations

from pathlib import Path
from urllib.parse import urlsplit

import pytest

from flows.app.runtime import environment
from flows.registration import due_at
from ml.config import Params
from ml.workspace import Workspace

LISTEN = "0A"  # TCP state in /proc/net/tcp*
LOOPBACK = {"0100007F", "00000000000000000000000001000000"}  # 127.0.0.1, ::1 as the kernel writes them


def test_prefect_server_host_is_loopback_unless_configured(tmp_path, monkeypatch):
    ws = Workspace(tmp_path)
    monkeypatch.delenv("PREFECT_SERVER_API_HOST", raising=False)
    assert environment(ws, Params())["PREFECT_SERVER_API_HOST"] == "127.0.0.1"
    monkeypatch.setenv("PREFECT_SERVER_API_HOST", "0.0.0.0")
    assert environment(ws, Params())["PREFECT_SERVER_API_HOST"] == "0.0.0.0"  # an explicit choice


def _listeners(port: int) -> list[str]:
    """Hex local addresses of the sockets listening on ``port``, from ``/proc/net/tcp`` and
    ``tcp6`` (lines ``sl local_address:PORT rem_address st ...``, hex, addresses as the kernel
    stores them: 127.0.0.1 is ``0100007F``)."""
    found = []
    for table in (Path("/proc/net/tcp"), Path("/proc/net/tcp6")):
        if not table.is_file():
            continue
        for line in table.read_text().splitlines()[1:]:
            local, state = line.split()[1], line.split()[3]
            address, _, hex_port = local.partition(":")
            if state == LISTEN and int(hex_port, 16) == port:
                found.append(address)
    return found


def test_the_prefect_api_server_listens_on_loopback_only(prefect_api):
    if not Path("/proc/net/tcp").is_file():
        pytest.skip("/proc/net/tcp is absent: cannot list listening sockets here")
    from prefect.settings import PREFECT_API_URL

    url = urlsplit(str(PREFECT_API_URL.value()))
    addresses = _listeners(url.port)
    assert addresses, f"nothing listens on port {url.port} ({url.geturl()})"
    assert set(addresses) <= LOOPBACK, f"port {url.port} is bound to {addresses}, not only loopback"


def test_a_deployment_run_is_due_at_its_schedule_or_when_it_got_a_concurrency_slot():
    straight = [(100.0, "Scheduled"), (101.5, "Pending"), (102.0, "Running")]
    assert due_at(100.0, straight) == 100.0
    queued = [(100.0, "Scheduled"), (101.0, "AwaitingConcurrencySlot"),
              (130.0, "AwaitingConcurrencySlot"), (141.0, "Pending"), (142.0, "Running")]
    assert due_at(100.0, list(reversed(queued))) == 141.0  # order of the API's answer is free
    assert due_at(200.0, queued) == 200.0  # scheduled for later than the wait ended


def _servers_of(prefect_home: Path) -> list:
    """Live Prefect API server processes whose PREFECT_HOME is ``prefect_home``."""
    import psutil

    found = []
    for proc in psutil.process_iter(["cmdline"]):
        try:
            if any("prefect.server.api.server:create_app" in part for part in proc.info["cmdline"] or []) \
                    and proc.environ().get("PREFECT_HOME") == str(prefect_home):
                found.append(proc)
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
    return found


def test_the_temporary_server_answers_on_loopback_and_stops(tmp_path, monkeypatch):
    import urllib.request

    from flows.app.runtime import TemporaryPrefectServer

    monkeypatch.setenv("PREFECT_HOME", str(tmp_path / "prefect"))
    monkeypatch.delenv("PREFECT_API_URL", raising=False)
    server = TemporaryPrefectServer()
    try:
        server.wait_until_up(120)
        with urllib.request.urlopen(f"{server.api_url}/health", timeout=5) as reply:
            assert reply.status == 200
        if Path("/proc/net/tcp").is_file():
            assert set(_listeners(server.port)) <= LOOPBACK
        assert len(_servers_of(tmp_path / "prefect")) == 1
    finally:
        server.stop()
    assert server.process.poll() is not None and _servers_of(tmp_path / "prefect") == []


@pytest.mark.slow
def test_a_cold_learn_without_a_prefect_server_registers_on_its_own_and_leaves_none(trained, tmp_path):
    import os
    import subprocess
    import sys

    from tests.flows.learning import make_captures

    cap = make_captures(trained, tmp_path / "kiwi")
    env = {k: v for k, v in os.environ.items() if not k.startswith("PREFECT_API")}
    done = subprocess.run([str(Path(sys.executable).with_name("objreg")), "learn", "--label", "kiwi",
                           "--captures", str(cap / "front"), "--captures-back", str(cap / "back"),
                           "-w", str(trained)], env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 0, done.stdout[-2000:] + done.stderr[-2000:]
    assert "ran cold" in done.stdout and "kiwi" in done.stdout
    assert _servers_of(trained / ".prefect") == []  # stopped with the command


def test_a_temporary_server_that_dies_at_start_is_one_error_naming_its_exit_code(monkeypatch):
    import subprocess
    import sys

    from flows.app.runtime import TemporaryPrefectServer

    monkeypatch.setattr(TemporaryPrefectServer, "_launch",
                        lambda self: subprocess.Popen([sys.executable, "-c", "raise SystemExit(1)"]))
    server = TemporaryPrefectServer()
    with pytest.raises(RuntimeError, match=r"did not start within 30 s \(it exited with code 1\)"):
        server.wait_until_up(30)
