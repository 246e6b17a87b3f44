"""Services down and data touched behind objreg's back: a registration fails before changing
anything (or completes and says what Prefect missed), in seconds, with a line naming the cause.

Real faults: a closed port for MLflow and Prefect, a Prefect server stopped mid-run, a DVC
remote that is a file, a free-space requirement the disk cannot meet, an edited data image.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest

from flows.app.runtime import environment
from flows.data import data_checkout
from flows.learn_object import LearnError, learn_object
from flows.learn_request import check_request
from ml.dataset.versioning import DataChangeError, DataRepo
from ml.learn.request import LearnRequest
from ml.tracking import CHAMPION, connect, get_version
from ml.workspace import Workspace
from tests.flows.learning import LEARN, data_state, make_captures, set_params

pytestmark = pytest.mark.slow
OBJREG = str(Path(sys.executable).with_name("objreg"))
RETRIES = {"workspace": {"service_retries": 1}}  # 1 s of backoff, not 7


def _closed_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _champion(workspace: Path) -> str:
    ws = Workspace(workspace)
    params = ws.load_params()
    return get_version(connect(ws.mlflow_tracking_uri(params)), params.detector_model,
                       CHAMPION).version


def test_mlflow_unreachable_fails_in_seconds_and_changes_nothing(workspace, tmp_path, monkeypatch):
    set_params(workspace, {**LEARN, **RETRIES})
    ws = Workspace(workspace)
    for key, value in environment(ws, ws.load_params()).items():
        if key.startswith("MLFLOW_HTTP_"):
            monkeypatch.setenv(key, value)  # what `objreg` sets: bounded retries
    monkeypatch.setenv("MLFLOW_TRACKING_URI", f"http://127.0.0.1:{_closed_port()}")
    cap = make_captures(workspace, tmp_path / "kiwi")
    before = data_state(workspace)
    t0 = time.perf_counter()
    with pytest.raises(LearnError, match=r"MLflow at http://127.0.0.1:\d+ did not answer.*after 1 "
                                         r"retries\); nothing was changed"):
        learn_object(workspace=str(workspace), label="kiwi",
                     captures=str(cap / "front"), captures_back=str(cap / "back"))
    assert time.perf_counter() - t0 < 30
    assert data_state(workspace) == before
    assert not any(ws.staging_dir.glob("kiwi-*"))


def test_prefect_api_unreachable_fails_before_anything_changes(trained, tmp_path):
    cap = make_captures(trained, tmp_path / "kiwi")
    before = data_state(trained)
    env = {**os.environ, "OBJREG_WORKSPACE": str(trained),
           "PREFECT_API_URL": f"http://127.0.0.1:{_closed_port()}/api"}
    done = subprocess.run([OBJREG, "learn", "--label", "kiwi", "--captures", str(cap / "front")],
                          env=env, capture_output=True, text=True, timeout=300)
    assert done.returncode == 1, done.stdout[-2000:] + done.stderr[-2000:]
    assert "error: Failed to reach API at http://127.0.0.1:" in done.stderr
    assert data_state(trained) == before and _champion(trained) == "1"


def _prefect_server(home: Path) -> tuple[subprocess.Popen, str]:
    """A Prefect API server of its own (stopping it must not stop the test session's)."""
    port = _closed_port()
    env = {**os.environ, "PREFECT_HOME": str(home), "PREFECT_UI_ENABLED": "0",
           "PREFECT_SERVER_ANALYTICS_ENABLED": "false"}
    env.pop("PREFECT_API_URL", None)
    server = subprocess.Popen([sys.executable, "-m", "uvicorn", "--factory",
                               "prefect.server.api.server:create_app", "--host", "127.0.0.1",
                               "--port", str(port), "--log-level", "error"], env=env)
    url = f"http://127.0.0.1:{port}/api"
    deadline = time.time() + 120
    while time.time() < deadline:
        try:
            with urllib.request.urlopen(f"{url}/health", timeout=2):
                return server, url
        except OSError:
            time.sleep(0.5)
    server.kill()
    raise AssertionError("the Prefect server did not start in 120 s")


def test_prefect_server_gone_mid_run_the_registration_completes_and_says_so(trained, tmp_path):
    cap = make_captures(trained, tmp_path / "kiwi")
    server, url = _prefect_server(tmp_path / "prefect")
    env = {**os.environ, "OBJREG_WORKSPACE": str(trained), "PREFECT_API_URL": url}
    proc = subprocess.Popen([OBJREG, "learn", "--label", "kiwi", "--captures", str(cap / "front"),
                             "--captures-back", str(cap / "back")], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    seen = []
    try:
        for line in proc.stdout:
            seen.append(line)
            if "] train ..." in line:
                break
    finally:
        server.terminate()  # the API goes away while the model trains
        server.wait(30)
    out = "".join(seen) + proc.communicate(timeout=300)[0]
    assert "] train ..." in out, out[-3000:]

    # the work needs no API: it completes, is whole, and the operator is told what Prefect missed
    assert proc.returncode == 0, out[-3000:]
    assert "warning: the registration completed, but Prefect did not record its end" in out
    assert "objreg-detector v2 is champion" in out
    ws = Workspace(trained)
    repo = DataRepo(ws, ws.load_params().workspace)
    assert repo.status().clean and "kiwi" in repo.classes().names
    assert _champion(trained) == "2"


def test_dvc_remote_unwritable_rolls_the_data_back(trained, tmp_path):
    remote = trained / ".dvc-remote"
    shutil.rmtree(remote)
    remote.write_text("a file where the remote folder should be")
    cap = make_captures(trained, tmp_path / "kiwi")
    before = data_state(trained)
    with pytest.raises(DataChangeError, match=r"rolled back: `dvc push data.dvc` failed.*tried 2 times"):
        learn_object(workspace=str(trained), label="kiwi",
                     captures=str(cap / "front"), captures_back=str(cap / "back"))
    assert data_state(trained) == before and _champion(trained) == "1"
    ws = Workspace(trained)
    assert DataRepo(ws, ws.load_params().workspace).status().clean


def test_too_little_disk_is_refused_before_anything_changes(trained, tmp_path):
    set_params(trained, {"workspace": {"min_free_mb": 1e12}})  # a petabyte: no test disk has that
    cap = make_captures(trained, tmp_path / "kiwi")
    before = data_state(trained)
    with pytest.raises(LearnError, match=r"disk nearly full: [\d,]+ MB free on .* needs about "
                                         r"[\d,]+ MB; nothing was changed"):
        check_request(LearnRequest(workspace=str(trained), label="kiwi",
                                  captures=str(cap / "front")))
    with pytest.raises(LearnError, match="disk nearly full"):
        learn_object(workspace=str(trained), label="kiwi", captures=str(cap / "front"))
    assert data_state(trained) == before


def test_data_edited_behind_objregs_back_is_refused_and_checkout_restores_it(trained, tmp_path):
    ws = Workspace(trained)
    repo = DataRepo(ws, ws.load_params().workspace)
    image = ws.data_dir / repo.manifest()["image"].iloc[0]
    original = image.read_bytes()
    image.write_bytes(original[:-200])  # a tampered (truncated) training image
    cap = make_captures(trained, tmp_path / "kiwi")
    version = repo.current_version()
    with pytest.raises(LearnError, match=r"data/ differs from its recorded version .*objreg data "
                                         r"checkout .*nothing was changed"):
        learn_object(workspace=str(trained), label="kiwi", captures=str(cap / "front"))
    assert repo.current_version() == version and "kiwi" not in repo.classes().names

    data_checkout(str(trained), version)
    assert image.read_bytes() == original and repo.status().clean
