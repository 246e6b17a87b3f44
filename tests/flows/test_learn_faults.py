"""A registration killed (SIGKILL) while it trains: nothing half-done, and the rerun completes."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from flows.base_training import base_training
from ml.dataset.versioning import DataRepo
from ml.tracking import CHAMPION, connect, get_version
from ml.workspace import Workspace
from tests.flows.test_learn_object import LEARN, _captures, _set

pytestmark = pytest.mark.slow
OBJREG = str(Path(sys.executable).with_name("objreg"))


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode() + p.read_bytes())
    return h.hexdigest()


def _learn(cap: Path, env: dict) -> subprocess.Popen:
    return subprocess.Popen([OBJREG, "learn", "--label", "kiwi", "--captures", str(cap / "front"),
                             "--captures-back", str(cap / "back")], env=env,
                            stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)


def test_killed_while_training_then_the_rerun_completes(workspace, tmp_path):
    _set(workspace, {**LEARN, "registry": {"new_class_min_ap50": 0.0, "max_old_class_drop": 1.0}})
    base_training(str(workspace), time_budget_s=3.0)
    _set(workspace, {"learn": {"max_train_s": 120.0}})  # long enough to be killed in
    ws = Workspace(workspace)
    repo = DataRepo(ws, ws.load_params().workspace)
    before = repo.current_version()
    cap = _captures(workspace, tmp_path / "kiwi")
    captured = _digest(cap)
    env = {**os.environ, "OBJREG_WORKSPACE": str(workspace)}
    env.pop("PREFECT_API_URL", None)

    proc = _learn(cap, env)
    seen = []
    deadline = time.time() + 300
    for line in proc.stdout:
        seen.append(line)
        if "] train ..." in line or time.time() > deadline:
            break
    time.sleep(3)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(30)
    assert any("] train ..." in line for line in seen), "".join(seen[-30:])

    # the data holds the new version whole (committed before training), the champion is unmoved,
    # and every captured image is still where the operator put it
    after = repo.current_version()
    assert after != before and "kiwi" in repo.classes().names
    assert repo.status().clean
    params = ws.load_params()
    client = connect(ws.mlflow_tracking_uri(params))
    assert get_version(client, "objreg-detector", CHAMPION).version == "1"
    assert _digest(cap) == captured

    _set(workspace, {"learn": {"max_train_s": 4.0}})
    rerun = _learn(cap, env)
    out = rerun.communicate(timeout=600)[0]
    assert rerun.returncode == 0, out[-3000:]
    assert "already in the data: continuing" in out
    assert repo.current_version() == after  # not stored twice
    champion = get_version(client, "objreg-detector", CHAMPION)
    assert champion.version == "2" and champion.tags["label"] == "kiwi"
