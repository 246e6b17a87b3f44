"""The learn-object flow on a tiny real workspace: git, DVC, MLflow, Prefect, simulated captures."""

from __future__ import annotations

import json
import subprocess

import pytest
import torch

from flows.learn_object import LearnError, learn_object
from flows.registration import StageClock
from ml.dataset.versioning import DataRepo
from ml.detector.checkpoint import load_checkpoint, read_sidecar
from ml.learn import BudgetError
from ml.registry import resolve_checkpoint
from ml.tracking import CHAMPION, connect, get_version
from ml.workspace import Workspace
from tests.flows.learning import LEARN, data_state, make_captures, set_params

pytestmark = pytest.mark.slow


def test_learn_registers_a_model_that_knows_the_new_object(trained, tmp_path):
    cap = make_captures(trained, tmp_path / "kiwi", session_zoom=3.0)  # close-ups
    before, _ = data_state(trained)
    set_params(trained, {"registry": {"new_class_min_ap50": 0.0, "max_old_class_drop": 1.0},
                   "loss": {"kind": "intraspread_objectosphere"}})  # the paper's loss, from params
    info = learn_object(workspace=str(trained), label="kiwi",
                        captures=str(cap / "front"), captures_back=str(cap / "back"))

    ws = Workspace(trained)
    params = ws.load_params()
    repo = DataRepo(ws, params.workspace)
    assert info["data_version"] == repo.current_version() != before
    assert "kiwi" in repo.classes().names
    assert info["time_budget_s"] == params.learn.time_budget_s  # not the warm worker's
    looks = info["training"]["before_training_s"]  # the row's start, the confusion look, set-up
    assert set(looks) == {"imprint", "confusion", "setup"} and min(looks.values()) >= 0
    # the set-up and the looks come out of the training's seconds: the stage keeps to them,
    # within a step (beside the other test worker a fresh-clone run, 2026-12-24, took 5.9 s of 4)
    step_s = info["training"]["seconds"] / max(1, info["training"]["steps"])
    assert info["stages_s"]["train"] <= info["train_budget_s"] + 1.5 + step_s, info["training"]
    assert info["judge_estimate_s"] > 0  # what the budget kept for the judge stage
    rows = repo.manifest()
    session = rows[rows["session"] == info["session"]]
    assert set(session["split"]) == {"train", "test"} and set(session["class_name"]) == {"kiwi"}
    assert session["box_source"].str.startswith("auto:").all()
    assert info["views"]["train"] + info["views"]["test"] == info["ingest"]["labelled"]

    client = connect(ws.mlflow_tracking_uri(params))
    champion = get_version(client, params.detector_model, CHAMPION)
    assert champion.version == info["registered"]["version"] == "2"
    assert champion.tags["label"] == "kiwi" and champion.tags["data_version"] == info["data_version"]
    description = client.get_model_version(params.detector_model, "2").description
    assert description.startswith("added kiwi: promoted, sure: ") and "; kiwi AP50 " in description
    assert info["passes"][0]["pass"] == 1 and info["verdict"]["advice"] is None  # promoted: no advice
    assert info["certainty"] == info["verdict"]["certainty"] and 0.5 <= info["certainty"] <= 1.0
    assert all({"ci_low", "ci_high"} <= set(row) for row in info["table"])  # the gate's spread
    assert description.endswith(f"data {info['data_version'][:8]}")
    assert client.get_run(info["run_id"]).data.tags["mlflow.note.content"] == description
    assert "eval/detections.jpg" in [a.path for a in client.list_artifacts(info["run_id"], "eval")]
    # the learning curve is drawn after registering, off the budget's clock, and not summarised
    assert "plots/learning_curve.png" in [a.path for a in client.list_artifacts(info["run_id"], "plots")]
    assert "curve" not in info["training"]
    from prefect.client.orchestration import get_client
    from prefect.client.schemas.filters import ArtifactFilter, ArtifactFilterKey

    with get_client(sync_client=True) as prefect:
        (sheet,) = prefect.read_artifacts(
            artifact_filter=ArtifactFilter(key=ArtifactFilterKey(any_=["learn-detections"])), limit=1)
    assert "data:image/jpeg;base64," in sheet.data  # the picture itself, on the run page
    weights, _ = resolve_checkpoint(CHAMPION, ws, client, params.detector_model)
    assert read_sidecar(weights)["loss"]["kind"] == "intraspread_objectosphere"
    # learn.keep_old_rows (the default): the background and old-class rows are v1's, bit for bit
    old, new = (load_checkpoint(resolve_checkpoint(v, ws, client, params.detector_model)[0])
                .roi_heads.box_predictor for v in ("1", "2"))
    kept = len(info["classes"])  # background + the old classes = all classes but kiwi, + 1
    assert torch.equal(new.cls_score.weight[:kept], old.cls_score.weight)
    assert torch.equal(new.bbox_pred.bias[: 4 * kept], old.bbox_pred.bias)
    assert new.cls_score.weight.shape[0] == kept + 1  # and kiwi's row beside them
    assert {"a_ose", "wi_r80", "unknown_fp_s80"} <= set(info["open_set"])  # open-set metrics
    table = {r["class"]: r for r in info["table"]}
    assert table["kiwi"]["status"] == "new" and table["apple"]["status"] == "old"
    run = client.get_run(info["run_id"])
    assert "gate/ap50/kiwi" in run.data.metrics and "time/train_s" in run.data.metrics
    assert info["training"]["added"] == ["kiwi"] and info["training"]["new_images"] > 0
    # the champion looked at the kiwi's views: what it took them for (maybe nothing) is reported
    mistaken = info["training"]["mistaken_for"]
    assert isinstance(mistaken, dict) and set(mistaken) <= {"apple", "lime"}
    assert all(info["training"]["repeats"].get(c, 1) == 3 for c, share in mistaken.items() if share >= 0.25)
    from flows.reports import summary_markdown

    summary = summary_markdown(info)
    assert "| the champion took it for | " in summary
    facts = summary.split("\n\n")[1].splitlines()[2:]  # the first table's rows: two cells each
    assert len(facts) >= 9 and all(row.count("|") == 3 for row in facts), facts
    stages_row = next(row for row in facts if row.startswith("| stages |"))
    assert all(f"{stage} " in stages_row for stage in info["stages_s"])
    # base training cached the body's maps of the gate images: the judge found them and
    # computed only the new views'. (The training's own hits depend on which pictures its few
    # timed steps drew: on a loaded machine one step of new views only.)
    assert info["judge_feature_cache"]["hits"] > 0 and not info["judge_feature_cache"].get("rebuilt")
    assert info["training"]["feature_cache"] is not None
    assert not info["training"]["feature_cache"].get("rebuilt")
    memory = json.loads((trained / ".objreg" / "replay-memory.json").read_text())
    replayed = {i for entry in memory["classes"].values() for i in entry["images"]}
    shas = set(rows.loc[rows["image"].isin(replayed), "sha256"])
    stored = {p.name.rsplit("-", 1)[0] for p in (trained / ".objreg" / "cache" / "features").rglob("*.pt")}
    assert shas and shas <= stored  # the replay memory's maps, ready for the next registration
    # promoted, so the next registration was primed: kiwi's replay memory chosen, and the
    # maps of kiwi's memorised views (and of the pictures without a known object) stored
    assert set(memory["classes"]) == set(info["classes"]) and memory["classes"]["kiwi"]["images"]
    assert set(session.loc[session["image"].isin(memory["classes"]["kiwi"]["images"]), "sha256"]) <= stored
    assert info["primed_next"]["replay_classes"] == len(info["classes"])
    assert info["primed_next"]["body_maps_computed"] > 0
    assert set(info["stages_s"]) >= {"check", "ingest", "label", "merge", "train", "judge", "register"}
    # the views are close-ups: each held-out one was judged again at the old objects' sizes,
    # from a copy in the run's folder that no later gate looks up
    copies = list((ws.runs_dir / f"learn-{info['session']}" / "scene-views").glob("*.jpg"))
    remembered = json.loads((ws.state_dir / "cache" / "predictions" / f"{params.detector_model}-v2.json")
                            .read_text())["images"]
    held_out = set(session.loc[session["split"] == "test", "image"]) & set(remembered)
    assert held_out and info["gate_scene_views"] == len(copies) == len(held_out)
    assert not {str(c.resolve()) for c in copies} & set(remembered)
    log = subprocess.run(["git", "log", "--format=%s", "-3"], cwd=trained, capture_output=True,
                         text=True, check=True).stdout
    assert f"data: learn kiwi ({info['session']})" in log

    # the same captures again: nothing new to store, the class exists -> refused without --update
    with pytest.raises(Exception, match="already a class"):
        learn_object(workspace=str(trained), label="kiwi",
                     captures=str(cap / "front"), captures_back=str(cap / "back"))


BAD_LABELS = [("", "empty"), ("a/b", "a/b"), ("..", r"\.\."), ("apple", "already a class"),
              ("x" * 200, "long"), ("ki\nwi", "control|character"), ("$(rm -rf ~)", "character")]


def test_bad_labels_change_nothing(workspace, tmp_path):
    set_params(workspace, LEARN)
    cap = make_captures(workspace, tmp_path / "cap", views=4)
    before = data_state(workspace)
    for label, message in BAD_LABELS:
        with pytest.raises(Exception, match=message):
            learn_object(workspace=str(workspace), label=label, captures=str(cap / "front"))
    assert data_state(workspace) == before


def test_missing_captures_and_missing_champion_change_nothing(workspace, tmp_path):
    set_params(workspace, LEARN)
    before = data_state(workspace)
    cap = make_captures(workspace, tmp_path / "cap", views=4)
    with pytest.raises(LearnError, match="objreg train-base"):
        learn_object(workspace=str(workspace), label="kiwi", captures=str(cap / "front"))
    with pytest.raises(LearnError, match="absent: no such folder"):
        learn_object(workspace=str(workspace), label="kiwi", captures=str(tmp_path / "absent"))
    with pytest.raises(LearnError, match="no captures"):
        learn_object(workspace=str(workspace), label="kiwi")
    assert data_state(workspace) == before


def test_a_failure_after_the_data_commit_restores_the_data(trained, tmp_path):
    cap = make_captures(trained, tmp_path / "cap")
    before, _ = data_state(trained)
    # a budget too small to train in: found out after the data was committed
    set_params(trained, {"learn": {"time_budget_s": 2.0, "max_train_s": None}})
    with pytest.raises(BudgetError, match="raise --time-budget"):
        learn_object(workspace=str(trained), label="kiwi",
                     captures=str(cap / "front"), captures_back=str(cap / "back"))
    ws = Workspace(trained)
    repo = DataRepo(ws, ws.load_params().workspace)
    assert repo.current_version() == before and "kiwi" not in repo.classes().names
    assert repo.status().clean
    client = connect(ws.mlflow_tracking_uri(ws.load_params()))
    assert get_version(client, "objreg-detector", CHAMPION).version == "1"


def test_the_clock_counts_from_the_trigger_when_told():
    import time

    clock = StageClock(triggered_at=time.time() - 5.0)  # the operator asked 5 s ago
    assert 5.0 <= clock.elapsed < 6.0 and 5.0 <= clock.stages["startup"] < 6.0
    plain = StageClock()
    assert plain.elapsed < 1.0 and "startup" not in plain.stages


def test_time_queued_behind_another_registration_is_not_in_the_budget():
    import time

    clock = StageClock(triggered_at=time.time() - 5.0, queued_s=3.0)  # 3 of the 5 s in a queue
    assert clock.stages["queued"] == 3.0
    assert 2.0 <= clock.elapsed < 3.0 and 2.0 <= clock.stages["startup"] < 3.0


def test_a_capture_of_two_copies_registers_both_boxes_of_every_view(trained, tmp_path):
    """Each view shows two kiwis: flagged several_objects by the labeler, resolved with the
    champion (told here to know nothing: the tiny one knows little), and committed with both
    boxes."""
    cap = make_captures(trained, tmp_path / "kiwi", views=10, copies=2)
    set_params(trained, {"label": {"mixed_known_score": 1.0, "mixed_new_max_score": 1.0}})
    info = learn_object(workspace=str(trained), label="kiwi",
                        captures=str(cap / "front"), captures_back=str(cap / "back"))

    assert info["ingest"]["mixed"] == info["ingest"]["labelled"] >= 8
    ws = Workspace(trained)
    rows = DataRepo(ws, ws.load_params().workspace).manifest()
    session = rows[rows["session"] == info["session"]]
    assert set(session["class_name"]) == {"kiwi"}
    assert (session.groupby("image").size() == 2).all()


def test_a_refused_first_pass_gets_a_second_pass_aimed_at_it_and_advice(trained, tmp_path):
    """With seconds to spare (here: a 20 s training and no floor for the first pass), a first
    judgement that holds the new class back sends the kept seconds to a second pass that gives
    it more of each epoch, judged again on the same gate; held back still (the bar is out of
    reach), the registration ends with one line of advice, also on the version in MLflow."""
    cap = make_captures(trained, tmp_path / "kiwi")
    # the point figures decide (on its two held-out views the spread lets AP50 0.4 reach 1.0);
    # random new rows that a near-zero rate cannot move keep the bar out of reach in both passes
    # (at the default rate a 6 s first pass has reached AP50 1.0, and the test found no repair)
    set_params(trained, {"registry": {"new_class_min_ap50": 1.0, "max_old_class_drop": 1.0,
                                      "gate_resamples": 0},
                         # 12 s for the second pass: enough for its judge's estimate also when
                         # the other test worker makes this machine count 2-4x slower for it
                         "learn": {"max_train_s": 20.0, "first_pass_min_s": 0.0, "repair_share": 0.6,
                                   "lr": 1e-9, "new_class_init": "random"}})
    info = learn_object(workspace=str(trained), label="kiwi",
                        captures=str(cap / "front"), captures_back=str(cap / "back"))

    assert not info["promoted"] and info["registered"]["alias"] == "challenger"
    first, second = info["passes"]
    assert first["pass"] == 1 and not first["promoted"] and first["kept"] is False
    assert second["kept"] is True and "kiwi under its bar" in second["aim"]
    assert info["training"]["repair"]["weak"] == ["kiwi"] and info["training"]["repair"]["new_share"] == 0.7
    assert info["stages_s"]["repair"] > 0 and info["repair_budget_s"] > 0
    assert info["train_budget_s"] + info["repair_budget_s"] == pytest.approx(20.0, abs=0.11)
    advice = info["verdict"]["advice"]
    assert advice and "\n" not in advice
    ws = Workspace(trained)
    params = ws.load_params()
    version = connect(ws.mlflow_tracking_uri(params)).get_model_version(params.detector_model,
                                                                          info["registered"]["version"])
    assert version.tags["objreg.advice"] == advice
    from flows.reports import summary_markdown

    text = summary_markdown(info)
    assert "| passes | 1: " in text and " / 2 aimed at kiwi under its bar" in text
    assert f"objreg promote {info['registered']['version']} --reason" in text
    # the operator who knows better puts it into service knowingly; the reason stays on it
    import subprocess as sp
    import sys
    from pathlib import Path

    objreg = str(Path(sys.executable).with_name("objreg"))
    v = info["registered"]["version"]
    refused = sp.run([objreg, "promote", v, "-w", str(trained)], capture_output=True, text=True)
    assert refused.returncode == 1 and refused.stderr.strip().count("\n") == 0
    assert "say why" in refused.stderr and get_version(connect(ws.mlflow_tracking_uri(params)),
                                                       params.detector_model, CHAMPION).version == "1"
    missing = sp.run([objreg, "promote", "99", "--reason", "x", "-w", str(trained)], capture_output=True,
                     text=True)
    assert missing.returncode == 1 and "99" in missing.stderr
    done = sp.run([objreg, "promote", v, "--reason", "kiwi checked on the robot", "-w", str(trained)],
                  capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    client = connect(ws.mlflow_tracking_uri(params))
    promoted = client.get_model_version(params.detector_model, v)
    assert get_version(client, params.detector_model, CHAMPION).version == v
    assert promoted.tags["objreg.promote_reason"] == "kiwi checked on the robot"
    assert promoted.tags["objreg.promoted_over"] == "1"
    assert promoted.description.endswith("put into service by the operator: kiwi checked on the robot")
    assert "the next registration primed: replay memory of " in " ".join(done.stdout.split()), done.stdout
    memory = json.loads(ws.replay_memory_file.read_text())["classes"]
    assert memory["kiwi"]["images"] and memory["kiwi"]["model_version"] == v  # chosen by it, now
    assert "challenger" not in promoted.aliases
    from flows.app.registry import rollback

    assert rollback(ws, params, None) == f"champion: v{v} -> v1"  # and back, as from any promotion


def test_priming_the_next_registration_that_fails_is_logged_not_raised(workspace, tmp_path, caplog):
    """The model is registered before priming starts: a checkpoint that cannot be read leaves
    the registration standing, with a warning, and the replay memory as it was."""
    from tasks.learn import prime_next_registration

    ws = Workspace(workspace)
    params = ws.load_params()
    repo = DataRepo(ws, params.workspace)
    before = ws.replay_memory_file.read_bytes() if ws.replay_memory_file.is_file() else None
    primed = prime_next_registration(ws, repo.manifest(), repo.classes().names, params.learn,
                                     tmp_path / "missing.pt", "2", 0, 0.5)
    assert primed is None
    assert "the next registration was not primed" in caplog.text
    after = ws.replay_memory_file.read_bytes() if ws.replay_memory_file.is_file() else None
    assert after == before
