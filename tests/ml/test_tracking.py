import json
import os

import pytest

from ml.tracking import (
    CHAMPION,
    RegistryError,
    connect,
    download_checkpoint,
    ensure_experiment,
    flatten,
    get_version,
    list_versions,
    log_evaluation,
    log_metrics,
    log_params,
    register_checkpoint,
    set_alias,
)


def test_flatten_nested_params():
    assert flatten({"train": {"lr": 0.1, "opt": {"m": 0.9}}, "x": 1}) == {
        "train.lr": "0.1",
        "train.opt.m": "0.9",
        "x": "1",
    }


def test_logged_params_hold_no_secret(mlflow_uri, tmp_path):
    client = connect(mlflow_uri)
    run = client.create_run(ensure_experiment(client, "test-redact", tmp_path / "artifacts"))
    workspace = {"mlflow_tracking_uri": "https://alice:hunter2@mlflow.example.org/track",
                 "dvc_remote": "https://dvc.example.org/store?token=T0KEN&v=2",
                 "api_key": "K3Y"}
    log_params(client, run.info.run_id, {"workspace": workspace, "train": {"lr": 0.1}})
    params = client.get_run(run.info.run_id).data.params
    assert params["workspace.mlflow_tracking_uri"] == "https://alice:***@mlflow.example.org/track"
    assert params["workspace.dvc_remote"] == "https://dvc.example.org/store?token=***&v=2"
    assert params["workspace.api_key"] == "***" and params["train.lr"] == "0.1"
    stored = repr(params)
    assert not any(secret in stored for secret in ("hunter2", "T0KEN", "K3Y"))


def _fake_checkpoint(folder, value):
    folder.mkdir(parents=True)
    (folder / "model.json").write_text(json.dumps({"value": value}))
    return folder


def test_connect_leaves_the_process_environment_alone(mlflow_uri, monkeypatch):
    monkeypatch.delenv("MLFLOW_TRACKING_URI", raising=False)
    connect(mlflow_uri)
    assert "MLFLOW_TRACKING_URI" not in os.environ  # else the next workspace would use this store


def test_register_alias_and_download(mlflow_uri, tmp_path):
    client = connect(mlflow_uri)
    exp = ensure_experiment(client, "test-registry", tmp_path / "artifacts")
    assert ensure_experiment(client, "test-registry", tmp_path / "artifacts") == exp
    name = "test-detector"
    versions = []
    for value in (1, 2):
        run = client.create_run(exp)
        log_params(client, run.info.run_id, {"train": {"lr": value}})
        ckpt = _fake_checkpoint(tmp_path / f"ckpt{value}", value)
        versions.append(register_checkpoint(client, run.info.run_id, name, ckpt, {"data": "v"}))
        client.set_terminated(run.info.run_id)
    assert [v.version for v in versions] == ["1", "2"]
    assert client.get_run(versions[0].run_id).data.params["train.lr"] == "1"

    set_alias(client, name, CHAMPION, "1")
    champion = get_version(client, name, CHAMPION)
    assert champion.version == "1" and champion.tags["data"] == "v"
    folder = download_checkpoint(client, champion, tmp_path / "dl")
    assert json.loads((folder / "model.json").read_text()) == {"value": 1}

    set_alias(client, name, CHAMPION, "2")  # moving the alias is the whole promotion
    assert get_version(client, name, CHAMPION).version == "2"
    assert [v.version for v in list_versions(client, name)] == ["2", "1"]
    assert get_version(client, name, "1").aliases == ()


def test_missing_alias_says_what_to_run(mlflow_uri):
    client = connect(mlflow_uri)
    with pytest.raises(RegistryError, match="objreg train-base"):
        get_version(client, "never-registered", CHAMPION)
    with pytest.raises(RegistryError, match="no version 7"):
        get_version(client, "never-registered", "7")


def test_manifest_dataset_is_logged_without_warnings(mlflow_uri, tmp_path):
    import warnings

    import pandas as pd

    from ml.tracking import log_dataset, manifest_dataset

    manifest = pd.DataFrame({"image": ["a.jpg", "b.jpg"], "class_id": [1, 2], "x1": [0, 5]})
    (tmp_path / "data.dvc").write_text("outs: []\n")
    client = connect(mlflow_uri)
    run = client.create_run(client.create_experiment("e"))
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dataset = manifest_dataset(manifest, tmp_path / "data.dvc", "0123456789abcdef.dir")
        log_dataset(client, run.info.run_id, dataset, context="training")
    assert [str(w.message) for w in caught] == []
    logged = client.get_run(run.info.run_id).inputs.dataset_inputs[0].dataset
    assert (logged.name, logged.digest) == ("data-01234567", "0123456789abcdef.dir")


def test_an_evaluation_is_logged_under_its_prefix_with_safe_metric_names(mlflow_uri, tmp_path):
    import pandas as pd

    client = connect(mlflow_uri)
    run = client.create_run(ensure_experiment(client, "test-evaluation", tmp_path / "artifacts"))
    per_class = pd.DataFrame([{"class": "apple", "ap50": 0.9, "ap50_95": 0.5, "precision": 0.8,
                               "recall": 0.7, "n_gt": 10},
                              {"class": "red onion (big)", "ap50": 0.4, "ap50_95": 0.2,
                               "precision": 0.3, "recall": 0.6, "n_gt": 4}])
    confusion = pd.DataFrame({"apple": [3, 1]}, index=["apple", "background"])
    log_evaluation(client, run.info.run_id, "test", {"map50": 0.65, "backend": "pycocotools"},
                   per_class, confusion)
    metrics = client.get_run(run.info.run_id).data.metrics
    assert metrics["test/map50"] == 0.65 and "test/backend" not in metrics
    assert metrics["test/ap50/red_onion__big_"] == 0.4 and metrics["test/recall/apple"] == 0.7
    assert len(metrics) == 1 + 2 * 4
    files = {f.path for f in client.list_artifacts(run.info.run_id, "eval")}
    assert files == {"eval/test_per_class.json", "eval/test_confusion.json"}


def test_metrics_beyond_one_batch_are_all_logged(mlflow_uri, tmp_path):
    client = connect(mlflow_uri)
    run = client.create_run(ensure_experiment(client, "test-batch", tmp_path / "artifacts"))
    log_metrics(client, run.info.run_id, {f"m/{i}": float(i) for i in range(1203)})
    metrics = client.get_run(run.info.run_id).data.metrics
    assert len(metrics) == 1203 and metrics["m/1202"] == 1202.0
