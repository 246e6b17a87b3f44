import pytest
import yaml
from prefect.client.orchestration import get_client

from flows.app.deployments import BASE_RETRAIN, build_deployments
from flows.app.inference import detect, evaluate_model
from flows.app.registry import list_models, rollback
from flows.base_training import base_training
from ml.tracking import CHALLENGER, CHAMPION, RegistryError, connect, get_version
from ml.workspace import Workspace

pytestmark = pytest.mark.slow


def _set(workspace, section, **values):
    path = workspace / "params.yaml"
    raw = yaml.safe_load(path.read_text())
    raw.setdefault(section, {}).update(values)
    path.write_text(yaml.safe_dump(raw))


def test_base_training_registers_a_champion_and_rollback_moves_it(workspace, tmp_path):
    ws = Workspace(workspace)
    info = base_training(str(workspace), time_budget_s=5.0)
    params = ws.load_params()
    client = connect(ws.mlflow_tracking_uri(params))
    champion = get_version(client, params.detector_model, CHAMPION)
    assert info["registered"] == {"model": "objreg-detector", "version": champion.version,
                                  "alias": CHAMPION}
    assert champion.tags["data_version"] == info["data_version"]
    run = client.get_run(info["run_id"])
    assert run.info.status == "FINISHED"
    description = client.get_model_version("objreg-detector", champion.version).description
    assert description.startswith("base training: test mAP50 0.") and "; promoted; data " in description
    assert run.data.tags["mlflow.note.content"] == description
    assert "eval/detections.jpg" in [a.path for a in client.list_artifacts(run.info.run_id, "eval")]
    assert run.data.tags["data.version"] == info["data_version"]
    (dataset,) = run.inputs.dataset_inputs
    assert dataset.dataset.digest == info["data_version"][:36]
    assert run.data.params["train.time_budget_s"] == "5.0"
    assert "test/map50" in run.data.metrics and "test/ap50/apple" in run.data.metrics
    # training itself ends inside the budget (ml.engine's tests pin the 5 %); the rest of the
    # task is the final checkpoint and the MLflow report (curve, sample images)
    assert info["training"]["stop_reason"] == "time_budget"
    assert info["training"]["seconds"] < 5.0 + 15.0
    # the promotion primed the first registration: replay memory, body maps, and the judging
    # speed a rehearsed judgement measured (instead of the budget's guess)
    from ml.learn.budget import (
        GUESSED_BODY_S_PER_IMAGE,
        GUESSED_JUDGE_S_PER_IMAGE,
        body_seconds_per_image,
        judge_seconds_per_image,
    )

    assert (ws.state_dir / "replay-memory.json").is_file()
    stored = {p.name.rsplit("-", 1)[0] for p in (ws.state_dir / "cache" / "features").rglob("*.pt")}
    # every registration replays the pictures without a known object: theirs are stored too
    from ml.dataset.versioning import DataRepo
    from ml.learn.merge import negative_images

    manifest = DataRepo(ws, params.workspace).manifest()
    negatives = negative_images(manifest)
    assert negatives and set(manifest.loc[manifest["image"].isin(negatives), "sha256"]) <= stored
    measured = judge_seconds_per_image(ws.state_dir)
    assert 0 < measured and measured != GUESSED_JUDGE_S_PER_IMAGE
    # and one image's body maps, which the new object's held-out views will need
    body = body_seconds_per_image(ws.state_dir)
    assert 0 < body and body != GUESSED_BODY_S_PER_IMAGE

    # the registered model is usable by reference
    out = tmp_path / "preds.json"
    assert "detections in" in detect(ws, params, CHAMPION, [ws.data_dir / "images"], out, 0.0)
    assert "mAP50" in evaluate_model(ws, params, CHAMPION, "test")

    # a model that fails the gate stays challenger; the champion does not move
    _set(workspace, "registry", base_min_map50=1.0)
    second = base_training(str(workspace), time_budget_s=3.0)
    assert second["registered"]["alias"] == CHALLENGER and "< gate" in second["gate"]
    assert get_version(client, "objreg-detector", CHAMPION).version == champion.version

    # promote a third, then roll back to the first
    _set(workspace, "registry", base_min_map50=0.0)
    third = base_training(str(workspace), time_budget_s=3.0)
    assert get_version(client, "objreg-detector", CHAMPION).version == third["registered"]["version"]
    listing = list_models(ws, ws.load_params())
    assert f"v{third['registered']['version']}" in listing and "champion" in listing
    assert rollback(ws, ws.load_params(), None).endswith(f"v{champion.version}")
    assert get_version(client, "objreg-detector", CHAMPION).version == champion.version
    with pytest.raises(RegistryError, match="was champion before"):
        rollback(ws, ws.load_params(), None)


def test_base_training_without_classes_fails_clearly(workspace):
    ws = Workspace(workspace)
    from ml.dataset.versioning import DataRepo

    repo = DataRepo(ws, ws.load_params().workspace)
    from ml.dataset.change import DataChange

    repo.commit_change("retire all", DataChange(retire_classes=["apple", "lime"]))
    with pytest.raises(ValueError, match="no classes yet"):
        base_training(str(workspace), time_budget_s=2.0)


def test_base_training_refuses_data_edited_behind_objregs_back(workspace):
    from ml.dataset.versioning import DataRepo, DataRepoError
    from ml.tracking import list_versions

    ws = Workspace(workspace)
    params = ws.load_params()
    stray = ws.data_dir / "images" / "stray.jpg"  # a file put into data/ by hand
    stray.write_bytes(next((ws.data_dir / "images").rglob("*.jpg")).read_bytes())
    with pytest.raises(DataRepoError, match=r"differs from its recorded version .*objreg data checkout"):
        base_training(str(workspace), time_budget_s=2.0)
    client = connect(ws.mlflow_tracking_uri(params))
    assert list_versions(client, params.detector_model) == []  # nothing registered
    assert not DataRepo(ws, params.workspace).status().clean  # and the edit is left for a person


def test_serve_registers_the_base_retrain_deployment_with_its_schedule(workspace):
    ws = Workspace(workspace)
    params = ws.load_params()
    deployment = next(d for d in build_deployments(ws, params) if d.name == BASE_RETRAIN)
    deployment_id = deployment.apply()
    with get_client(sync_client=True) as client:
        stored = client.read_deployment(deployment_id)
    assert stored.name == BASE_RETRAIN
    assert stored.parameters == {"workspace": str(ws.root)}
    (schedule,) = stored.schedules
    assert schedule.schedule.cron == params.serve.base_retrain_cron


def test_base_training_rebuilds_the_learned_labeler_when_the_data_changed(workspace):
    _set(workspace, "label", labeler="learned", labeler_time_budget_s=2.0)
    ws = Workspace(workspace)
    first = base_training(str(workspace), time_budget_s=3.0)
    assert first["labeler"]["model"] == "objreg-labeler" and first["labeler"]["version"] == "1"
    assert first["labeler"]["init"] == "fresh"  # label.learned_init's default
    client = connect(ws.mlflow_tracking_uri(ws.load_params()))
    labeler = get_version(client, "objreg-labeler", CHAMPION)
    assert labeler.tags["data_version"] == first["data_version"]
    again = base_training(str(workspace), time_budget_s=3.0)  # same data: nothing to rebuild
    assert again["labeler"] is None
