"""The warm worker's socket, from ``objreg learn``'s side: refused, unreachable and gone workers."""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time

import pytest

from flows.app.worker import RequestDoor
from flows.app.worker_client import (
    WorkerGone,
    WorkerRefused,
    WorkerUnreachable,
    read_record,
    send_request,
    worker_record_text,
)
from ml.learn.request import LearnRequest
from ml.workspace import Workspace

REQUEST = LearnRequest(workspace="/nowhere", label="kiwi")


@pytest.fixture
def door():
    """A worker's door on loopback (its requests never reach a Prefect server in these tests)."""
    server = RequestDoor("http://127.0.0.1:9/api", time.time())
    threading.Thread(target=server.serve_forever, daemon=True).start()
    yield server
    server.shutdown()
    server.server_close()


def _record(port: int, token: str, pid: int | None = None) -> dict:
    return {"pid": pid or os.getpid(), "port": port, "token": token}


def test_a_request_with_the_wrong_token_is_refused(door):
    with pytest.raises(WorkerRefused, match="wrong token"):
        send_request(_record(door.port, "not-" + door.token), REQUEST)


def test_a_port_nobody_listens_on_is_unreachable_not_gone():
    with socket.socket() as probe:  # a free port, closed again
        probe.bind(("127.0.0.1", 0))
        port = probe.getsockname()[1]
    with pytest.raises(WorkerUnreachable, match=f"port {port}"):
        send_request(_record(port, "x"), REQUEST)


def test_a_worker_that_hangs_up_mid_request_is_gone_and_events_before_reach_the_client():
    """The events sent before the connection closed are delivered, then WorkerGone."""
    server = socket.create_server(("127.0.0.1", 0))

    def answer_then_vanish() -> None:
        conn, _ = server.accept()
        with conn:
            message = json.loads(conn.makefile("rb").readline())
            assert message["request"]["label"] == "kiwi" and message["token"] == "t"
            # one event split over two packets, then a line that is not JSON
            conn.sendall(b'{"event": "place", "pl')
            time.sleep(0.1)
            conn.sendall(b'ace": 2}\n{"event": "line", "text": "[  1.0 s] train ..."}\nnoise\n')
            time.sleep(0.7)  # longer than a tick: the client keeps waiting

    thread = threading.Thread(target=answer_then_vanish)
    thread.start()
    events, ticks = [], []
    with server, pytest.raises(WorkerGone, match="stopped during the registration"):
        send_request(_record(server.getsockname()[1], "t"), REQUEST, events.append, ticks.append)
    thread.join()
    assert events == [{"event": "place", "place": 2}, {"event": "line", "text": "[  1.0 s] train ..."}]
    assert ticks and ticks[0] > 0


def test_a_record_is_trusted_only_from_a_live_worker_on_this_host(tmp_path):
    ws = Workspace(tmp_path)
    ws.state_dir.mkdir(parents=True)
    ws.worker_file.write_text(worker_record_text(os.getpid(), 4321, "tok", "http://x/api", str(tmp_path)))
    record = read_record(ws)
    assert record is not None and record["port"] == 4321 and record["token"] == "tok"
    dead = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"],
                          capture_output=True, text=True, check=True).stdout.strip()
    ws.worker_file.write_text(worker_record_text(int(dead), 4321, "tok", "http://x/api", str(tmp_path)))
    assert read_record(ws) is None  # its worker is gone
    older = json.loads(worker_record_text(os.getpid(), 4321, "tok", "", str(tmp_path)))
    del older["port"]  # a worker from before the socket
    ws.worker_file.write_text(json.dumps(older))
    assert read_record(ws) is None
