"""The workspace environment keeps the servers objreg starts on loopback."""

from __future__ import annotations

from pathlib import Path
from urllib.parse import urlsplit

import pytest

from flows.registration import due_at
from flows.runtime import environment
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
