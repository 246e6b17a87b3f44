from __future__ import annotations

import io
import json
import pickle
import zipfile

import pytest
import torch
from detector_params import tiny_params

from ml.detector import (
    CheckpointError,
    add_class,
    build_detector,
    load_checkpoint,
    read_sidecar,
    save_checkpoint,
    sidecar_path,
)


def _outputs(model, images):
    model.eval()
    with torch.inference_mode():
        return model(images)


@pytest.mark.parametrize("head", ["conv", "mlp"])
def test_round_trip_gives_the_same_model(tmp_path, images, head):
    torch.manual_seed(0)
    model = add_class(build_detector(["apple", "lime"], tiny_params(head=head)), "kiwi")
    path = tmp_path / "ckpt" / "model.pt"
    side = save_checkpoint(model, path, extra={"data_version": "abc123"})
    assert side == sidecar_path(path) == tmp_path / "ckpt" / "model.json"
    meta = json.loads(side.read_text())
    assert meta["classes"] == ["apple", "lime", "kiwi"] and meta["class_groups"] == [3, 1]
    assert meta["extra"] == {"data_version": "abc123"}
    assert meta["model"]["head"] == head and len(meta["sha256"]) == 64
    assert {"torch", "torchvision", "objreg"} <= set(meta["versions"])

    loaded = load_checkpoint(path)
    assert loaded.classes == model.classes and loaded.class_groups == [3, 1]
    assert not loaded.training
    for a, b in zip(_outputs(model, images), _outputs(loaded, images), strict=True):
        for key in ("boxes", "scores", "labels"):
            assert torch.equal(a[key], b[key])
    assert read_sidecar(path)["sha256"] == meta["sha256"]


@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")
def test_malicious_pickle_is_refused_and_never_runs(tmp_path):
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    model = build_detector(["a"], tiny_params())
    path = tmp_path / "model.pt"
    save_checkpoint(model, path)
    # a torch.save zip holding a pickle that would run code, with a matching (forged) sidecar
    buf = io.BytesIO()
    torch.save({"weight": Payload()}, buf)
    path.write_bytes(buf.getvalue())
    assert zipfile.is_zipfile(path)
    meta = json.loads(sidecar_path(path).read_text())
    import hashlib

    meta["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    sidecar_path(path).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(path)
    # a plain (legacy, non-zip) pickle too
    path.write_bytes(pickle.dumps({"weight": Payload()}))
    meta["sha256"] = hashlib.sha256(path.read_bytes()).hexdigest()
    sidecar_path(path).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="refused"):
        load_checkpoint(path)
    assert not marker.exists()


def test_tampered_weights_are_refused(tmp_path):
    model = build_detector(["a"], tiny_params())
    path = tmp_path / "model.pt"
    save_checkpoint(model, path)
    state = torch.load(path, weights_only=True)
    key = next(iter(state))
    state[key] = state[key] + 1.0
    torch.save(state, path)
    with pytest.raises(CheckpointError, match="sha256"):
        load_checkpoint(path)


def test_weights_without_sidecar_or_wrong_shape_are_refused(tmp_path):
    model = build_detector(["a"], tiny_params())
    path = tmp_path / "model.pt"
    save_checkpoint(model, path)
    sidecar_path(path).rename(tmp_path / "other.json")
    with pytest.raises(CheckpointError, match="no sidecar"):
        load_checkpoint(path)
    (tmp_path / "other.json").rename(sidecar_path(path))
    meta = json.loads(sidecar_path(path).read_text())
    meta["classes"] = ["a", "b"]
    meta["class_groups"] = [3]
    sidecar_path(path).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="do not fit"):
        load_checkpoint(path)
    with pytest.raises(CheckpointError, match="JSON"):
        save_checkpoint(model, tmp_path / "m2.pt", extra={"bad": object()})


def test_the_unknown_object_rule_travels_with_the_weights(tmp_path):
    model = build_detector(["apple", "lime"], tiny_params())
    path = tmp_path / "model.pt"
    save_checkpoint(model, path)
    assert "unknown_rejection" not in read_sidecar(path) and load_checkpoint(path).unknown_rejection is None
    rule = {"threshold": 12.5, "quantile": 0.05, "true_positives": 40, "fitted_on": "40 train images"}
    model.unknown_rejection = rule
    save_checkpoint(model, path)
    loaded = load_checkpoint(path)
    assert loaded.unknown_rejection == rule
    assert add_class(loaded, "kiwi").unknown_rejection is None  # fitted on the old classes: refit
    meta = read_sidecar(path)
    meta["unknown_rejection"] = {"threshold": "high"}
    sidecar_path(path).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="unknown_rejection lacks a numeric threshold"):
        load_checkpoint(path)


def test_a_body_rule_travels_with_the_weights_and_a_truncated_one_is_refused(tmp_path):
    import numpy as np

    from ml.openset.rejection import BODY, BodyRule

    model = build_detector(["apple", "lime"], tiny_params())
    body = BodyRule(np.arange(8.0).reshape(2, 4), np.eye(4))
    model.unknown_rejection = {"kind": BODY, "threshold": 30.0, "quantile": 0.01,
                               "true_positives": 20, "fitted_on": "test", **body.to_json()}
    path = tmp_path / "model.pt"
    save_checkpoint(model, path)
    loaded = BodyRule.from_json(load_checkpoint(path).unknown_rejection)
    np.testing.assert_array_equal(loaded.means, body.means)
    np.testing.assert_array_equal(loaded.precision, body.precision)
    meta = read_sidecar(path)
    meta["unknown_rejection"]["precision"] = meta["unknown_rejection"]["precision"][:-8]
    sidecar_path(path).write_text(json.dumps(meta))
    with pytest.raises(CheckpointError, match="body arrays do not decode"):
        load_checkpoint(path)
