"""A registration SIGKILLed at every stage in turn (``ml.faults`` failpoints), as real ``objreg
learn`` processes: after each kill the data is at the previous or the new version, whole; the
champion is unmoved; no captured image is lost; and the same command, rerun, completes."""

from __future__ import annotations

import hashlib
import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from flows.data import data_recover
from ml.dataset.versioning import DataRepo
from ml.faults import ENV, POINTS
from ml.tracking import CHAMPION, connect, get_version, list_versions
from ml.workspace import Workspace
from tests.flows.learning import make_captures, set_params

pytestmark = pytest.mark.slow
OBJREG = str(Path(sys.executable).with_name("objreg"))
# "data-versioned" (data.dvc written, not committed) is killed in tests/ml/dataset instead:
# here it would cost another process start for a path the data-write kill already takes.
KILLED = tuple(p for p in POINTS if p != "data-versioned")
BEFORE_THE_COMMIT = ("ingest", "label", "data-write")


def _digest(folder: Path) -> str:
    h = hashlib.sha256()
    for p in sorted(folder.rglob("*")):
        if p.is_file():
            h.update(p.relative_to(folder).as_posix().encode() + p.read_bytes())
    return h.hexdigest()


def _learn(cap: Path, env: dict, *extra: str) -> subprocess.CompletedProcess:
    return subprocess.run([OBJREG, "learn", "--label", "kiwi", "--captures", str(cap / "front"),
                           "--captures-back", str(cap / "back"), *extra], env=env,
                          stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, timeout=600)


def _whole(repo: DataRepo, data_dir: Path) -> None:
    """Manifest, files and data.dvc agree."""
    assert repo.status().clean, repo.status().summary()
    assert all((data_dir / image).is_file() for image in repo.manifest()["image"])


def test_killed_at_every_stage_nothing_is_lost_and_the_rerun_completes(
        trained, tmp_path, prefect_api_url):
    assert set(BEFORE_THE_COMMIT) < set(KILLED)
    workspace = trained
    set_params(workspace, {"learn": {"checkpoint_every_s": 0.5}})  # "train" dies at the first one
    ws = Workspace(workspace)
    params = ws.load_params()
    repo = DataRepo(ws, params.workspace)
    client = connect(ws.mlflow_tracking_uri(params))
    model = params.detector_model
    before = repo.current_version()
    cap = make_captures(workspace, tmp_path / "kiwi")
    captured = _digest(cap)
    env = {**os.environ, "OBJREG_WORKSPACE": str(workspace), "PREFECT_API_URL": prefect_api_url}
    committed, rows = None, None

    for point in KILLED:
        run = _learn(cap, {**env, ENV: point}, "--resume")
        assert run.returncode == -signal.SIGKILL, f"{point}: {run.stdout[-3000:]}"
        assert _digest(cap) == captured, f"{point}: the captures changed"
        assert get_version(client, model, CHAMPION).version == "1", point
        if repo.journal_file.exists():  # killed inside the data change: one command explains it
            assert "objreg data recover" in repo.status().summary()
            assert "rolled back" in data_recover(str(workspace))
        _whole(repo, ws.data_dir)
        version = repo.current_version()
        if point in BEFORE_THE_COMMIT:
            assert version == before and "kiwi" not in repo.classes().names, point
            continue
        session = repo.manifest()["session"].str.startswith("kiwi-")
        committed = committed or version
        rows = rows or int(session.sum())
        assert version == committed != before and int(session.sum()) == rows, point  # stored once
        if point == "register":
            assert "resuming the interrupted training" in run.stdout  # from the "train" kill
            orphan = [v for v in list_versions(client, model) if v.version == "2"]
            assert orphan and not orphan[0].aliases  # registered, never promoted

    done = _learn(cap, env, "--resume")
    assert done.returncode == 0, done.stdout[-3000:]
    assert "already in the data: continuing" in done.stdout
    assert repo.current_version() == committed
    champion = get_version(client, model, CHAMPION)
    assert champion.version == "3" and champion.tags["label"] == "kiwi"
    assert _digest(cap) == captured
    _whole(repo, ws.data_dir)
