"""The learn-object flow on a tiny real workspace: git, DVC, MLflow, Prefect, simulated captures."""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest
import yaml

from flows.base_training import base_training
from flows.learn_object import LearnError, learn_object
from ml.dataset.versioning import DataRepo
from ml.detector.checkpoint import read_sidecar
from ml.learn import BudgetError
from ml.registry import resolve_checkpoint
from ml.sim import capture_session
from ml.tracking import CHAMPION, connect, get_version
from ml.workspace import Workspace

pytestmark = pytest.mark.slow

# a registration small enough for a test: a few seconds of training, a handful of gate images
LEARN = {"learn": {"time_budget_s": 600.0, "max_train_s": 4.0, "reserve_s": 1.0,
                   "old_eval_max_images": 8},
         "ingest": {"min_images": 8}}


def _set(workspace: Path, values: dict) -> None:
    path = workspace / "params.yaml"
    raw = yaml.safe_load(path.read_text())
    for section, keys in values.items():
        raw.setdefault(section, {}).update(keys)
    path.write_text(yaml.safe_dump(raw))


def _captures(workspace: Path, out: Path, kind: str = "kiwi", views: int = 6, seed: int = 7) -> Path:
    capture_session(out, kind, Workspace(workspace).load_params().sim, seed, views_per_side=views)
    return out


def _state(workspace: Path) -> tuple[str | None, str]:
    """(data version, git status) — what a failed request must leave as it was."""
    ws = Workspace(workspace)
    version = DataRepo(ws, ws.load_params().workspace).current_version()
    status = subprocess.run(["git", "status", "--porcelain", "--", "data.dvc"], cwd=workspace,
                            capture_output=True, text=True, check=True).stdout
    return version, status


@pytest.fixture
def trained(workspace: Path) -> Path:
    _set(workspace, LEARN)
    base_training(str(workspace), time_budget_s=4.0)
    return workspace


def test_learn_registers_a_model_that_knows_the_new_object(trained, tmp_path):
    cap = _captures(trained, tmp_path / "kiwi")
    before, _ = _state(trained)
    _set(trained, {"registry": {"new_class_min_ap50": 0.0, "max_old_class_drop": 1.0},
                   "loss": {"kind": "intraspread_objectosphere"}})  # the paper's loss, from params
    info = learn_object(str(trained), "kiwi", str(cap / "front"), str(cap / "back"))

    ws = Workspace(trained)
    params = ws.load_params()
    repo = DataRepo(ws, params.workspace)
    assert info["data_version"] == repo.current_version() != before
    assert "kiwi" in repo.classes().names
    rows = repo.manifest()
    session = rows[rows["session"] == info["session"]]
    assert set(session["split"]) == {"train", "test"} and set(session["class_name"]) == {"kiwi"}
    assert session["box_source"].str.startswith("auto:").all()
    assert info["views"]["train"] + info["views"]["test"] == info["ingest"]["labelled"]

    client = connect(ws.mlflow_tracking_uri(params))
    champion = get_version(client, params.registry.detector_model_name, CHAMPION)
    assert champion.version == info["registered"]["version"] == "2"
    assert champion.tags["label"] == "kiwi" and champion.tags["data_version"] == info["data_version"]
    weights, _ = resolve_checkpoint(CHAMPION, ws, client, params.registry.detector_model_name)
    assert read_sidecar(weights)["loss"]["kind"] == "intraspread_objectosphere"
    assert {"a_ose", "wi_r80", "unknown_fp_s80"} <= set(info["open_set"])  # open-set metrics
    table = {r["class"]: r for r in info["table"]}
    assert table["kiwi"]["status"] == "new" and table["apple"]["status"] == "old"
    run = client.get_run(info["run_id"])
    assert "gate/ap50/kiwi" in run.data.metrics and "time/train_s" in run.data.metrics
    assert info["training"]["added"] == ["kiwi"] and info["training"]["new_images"] > 0
    assert set(info["stages_s"]) >= {"check", "ingest", "label", "merge", "train", "judge", "register"}
    log = subprocess.run(["git", "log", "--format=%s", "-3"], cwd=trained, capture_output=True,
                         text=True, check=True).stdout
    assert f"data: learn kiwi ({info['session']})" in log

    # the same captures again: nothing new to store, the class exists -> refused without --update
    with pytest.raises(Exception, match="already a class"):
        learn_object(str(trained), "kiwi", str(cap / "front"), str(cap / "back"))


BAD_LABELS = [("", "empty"), ("a/b", "a/b"), ("..", r"\.\."), ("apple", "already a class"),
              ("x" * 200, "long"), ("ki\nwi", "control|character"), ("$(rm -rf ~)", "character")]


def test_bad_labels_change_nothing(workspace, tmp_path):
    _set(workspace, LEARN)
    cap = _captures(workspace, tmp_path / "cap", views=4)
    before = _state(workspace)
    for label, message in BAD_LABELS:
        with pytest.raises(Exception, match=message):
            learn_object(str(workspace), label, str(cap / "front"))
    assert _state(workspace) == before


def test_missing_captures_and_missing_champion_change_nothing(workspace, tmp_path):
    _set(workspace, LEARN)
    before = _state(workspace)
    cap = _captures(workspace, tmp_path / "cap", views=4)
    with pytest.raises(LearnError, match="objreg train-base"):
        learn_object(str(workspace), "kiwi", str(cap / "front"))
    with pytest.raises(LearnError, match="absent: no such folder"):
        learn_object(str(workspace), "kiwi", str(tmp_path / "absent"))
    with pytest.raises(LearnError, match="no captures"):
        learn_object(str(workspace), "kiwi")
    assert _state(workspace) == before


def test_a_failure_after_the_data_commit_restores_the_data(trained, tmp_path):
    cap = _captures(trained, tmp_path / "cap")
    before, _ = _state(trained)
    # a budget too small to train in: found out after the data was committed
    _set(trained, {"learn": {"time_budget_s": 2.0, "max_train_s": None}})
    with pytest.raises(BudgetError, match="raise --time-budget"):
        learn_object(str(trained), "kiwi", str(cap / "front"), str(cap / "back"))
    ws = Workspace(trained)
    repo = DataRepo(ws, ws.load_params().workspace)
    assert repo.current_version() == before and "kiwi" not in repo.classes().names
    assert repo.status().clean
    client = connect(ws.mlflow_tracking_uri(ws.load_params()))
    assert get_version(client, "objreg-detector", CHAMPION).version == "1"
