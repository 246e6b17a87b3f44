import subprocess
from pathlib import Path

import pytest
import yaml

from flows.app.runtime import prepare_folder
from flows.init_workspace import init_workspace
from ml.config import Params, load_params
from ml.dataset.versioning import DataRepo
from ml.tracking import connect
from ml.workspace import Workspace
from tests.flows.tiny import TINY_PARAMS


def test_init_creates_git_dvc_mlflow_and_a_seed(initialised_template):
    ws = Workspace(initialised_template)
    params = ws.load_params()
    repo = DataRepo(ws, params.workspace)
    assert repo.status().clean
    manifest = repo.manifest()
    known = manifest[manifest["role"] == "known"]
    assert sorted(known["class_name"].unique()) == ["apple", "lime"]
    assert known.groupby("class_name").size().tolist() == [6, 6]
    assert set(manifest["split"]) == {"train", "test"}
    assert (manifest["role"] == "unknown").any()
    assert (initialised_template / "mlflow.db").is_file()
    connect(ws.mlflow_tracking_uri(params)).search_experiments()
    log = subprocess.run(["git", "log", "--format=%s"], cwd=ws.root, capture_output=True,
                         text=True, check=True).stdout
    assert "data: seed dataset" in log


def test_init_again_changes_nothing(workspace):
    ws = Workspace(workspace)
    before = ws.data_dvc.read_text()
    init_workspace(str(workspace))
    assert ws.data_dvc.read_text() == before


def test_a_fresh_clone_regenerates_the_committed_seed(workspace, tmp_path):
    """What a fresh clone of a workspace holds (data.dvc, no data/, no cache) becomes clean."""
    clone = tmp_path / "clone"
    subprocess.run(["git", "clone", "-q", str(workspace), str(clone)], check=True)
    assert not (clone / "data").exists()
    committed = (clone / "data.dvc").read_text()
    init_workspace(str(clone))
    assert (clone / "data.dvc").read_text() == committed
    assert DataRepo(Workspace(clone), load_params(clone / "params.yaml").workspace).status().clean


def test_prepare_folder_writes_default_params(tmp_path, monkeypatch):
    monkeypatch.delenv("OBJREG_WORKSPACE", raising=False)
    root = prepare_folder(tmp_path / "new")
    assert load_params(root / "params.yaml") == Params()
    (root / "params.yaml").write_text(yaml.safe_dump({"train": {"lr": 0.5}}))
    prepare_folder(root)  # an existing params.yaml is never overwritten
    assert load_params(root / "params.yaml").train.lr == 0.5


@pytest.mark.slow
def test_this_repository_is_a_workspace_whose_seed_matches_its_data_dvc(prefect_api, tmp_path):
    """A fresh clone of objreg itself: `objreg init` regenerates exactly the committed seed."""
    repo_root = Path(__file__).resolve().parents[2]
    if not (repo_root / ".git").exists() or not (repo_root / "data.dvc").is_file():
        pytest.skip("not running from a git checkout of objreg with its data.dvc")
    clone = tmp_path / "objreg"
    subprocess.run(["git", "clone", "-q", str(repo_root), str(clone)], check=True)
    committed = (clone / "data.dvc").read_text()
    init_workspace(str(clone))
    assert (clone / "data.dvc").read_text() == committed
    ws = Workspace(clone)
    assert DataRepo(ws, ws.load_params().workspace).status().clean


def test_init_without_seed_leaves_data_empty_for_an_import(prefect_api, tmp_path):
    """``objreg init --no-seed``: a cell with real data gets git, DVC and MLflow, no sim scenes."""
    root = tmp_path / "real"
    root.mkdir()
    (root / "params.yaml").write_text(yaml.safe_dump(TINY_PARAMS))
    summary = init_workspace(str(root), seed=False)
    assert "no seed" in summary
    ws = Workspace(root)
    repo = DataRepo(ws, ws.load_params().workspace)
    assert repo.status().clean
    assert len(repo.manifest()) == 0
    assert not list((root / "data").rglob("*.jpg"))
    log = subprocess.run(["git", "log", "--format=%s"], cwd=root, capture_output=True, text=True,
                         check=True).stdout
    assert "seed dataset" not in log
