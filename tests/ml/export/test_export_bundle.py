"""The export bundle of a tiny detector: DPU parts, checker, INT8 scales, edge == torch."""

from __future__ import annotations

import json
import re
import shutil
import subprocess
import sys

import numpy as np
import pytest
import torch

from ml.config import ExportParams
from ml.detector import build_detector
from ml.edge import BundleError, EdgeDetector
from ml.edge.runtime import BODY_TOP
from ml.evaluation import predict
from ml.export import check_model, describe, export_bundle
from ml.export.parts import BoxHeadPart, export_onnx
from ml.export.quantize import check_pow2
from ml.export.verify import match_report
from ml.openset.rejection import (
    BODY,
    BodyRule,
    edge_prediction,
    label_unknowns,
    rejection_rule,
    unknown_mask,
)
from tests.ml.detector.detector_params import tiny_params

CLASSES = ["red", "green"]


def _scenes(n: int, seed: int) -> tuple[list[np.ndarray], list[dict]]:
    """Textured 96x72 images with one red and one green rectangle, and their boxes."""
    rng = np.random.default_rng(seed)
    images, targets = [], []
    for _ in range(n):
        im = rng.integers(120, 255, (72, 96, 3), dtype=np.uint8)
        boxes = []
        for colour in ((200, 30, 30), (30, 170, 40)):
            w, h = rng.integers(14, 30, 2)
            x, y = rng.integers(0, 96 - w), rng.integers(0, 72 - h)
            im[y:y + h, x:x + w] = colour
            boxes.append([x, y, x + w, y + h])
        images.append(im)
        targets.append({"boxes": torch.tensor(boxes, dtype=torch.float32), "labels": torch.tensor([1, 2])})
    return images, targets


def _model(head: str = "conv"):
    """An untrained tiny detector made non-degenerate without training (which takes minutes on
    this CPU): BatchNorm statistics recalibrated on the scenes (at init they squash every
    feature map to a constant), logits spread out. Then no two detections tie in score."""
    model = build_detector(CLASSES, tiny_params(head=head, box_score_thresh=0.2))
    images, _ = _scenes(8, seed=0)
    batch, _ = model.transform([torch.from_numpy(im).permute(2, 0, 1).float() / 255 for im in images])
    for m in model.backbone.modules():
        if isinstance(m, torch.nn.BatchNorm2d):
            m.momentum = None  # a plain average over the recalibration passes
    model.backbone.train()
    with torch.no_grad():
        for _ in range(3):
            model.backbone(batch.tensors)
        model.roi_heads.box_predictor.cls_score.weight.mul_(10.0)
        model.rpn.head.cls_logits.weight.mul_(10.0)
    return model.eval()


def _torch_dets(model, images):
    with torch.no_grad():
        outs = model([torch.from_numpy(im).permute(2, 0, 1).float() / 255 for im in images])
    return [(o["boxes"].numpy(), o["labels"].numpy(), o["scores"].numpy()) for o in outs]


def _edge_dets(bundle, precision, images):
    edge = EdgeDetector(bundle, precision)
    return [(d.boxes, d.labels, d.scores) for d in map(edge.detect, images)]


def _norm_median(model, images) -> float:
    """Halfway between the two middle detection norms: no norm sits on the threshold."""
    norms = torch.cat([p["feature_norm"] for p in predict(model, images)]).sort().values
    middle = len(norms) // 2
    return float(norms[middle - 1 : middle + 1].mean())


@pytest.fixture(scope="module")
def bundle(tmp_path_factory):
    model = _model()
    # a rule whose threshold splits the test scenes' detections in two: both marks get checked
    model.unknown_rejection = rejection_rule(_norm_median(model, _scenes(6, seed=2)[0]), 0.05, 9, "test")
    calibration, _ = _scenes(4, seed=1)
    out = tmp_path_factory.mktemp("bundle")
    # a few fine-tune steps: the path runs; what they buy is measured in tests/ml/export/test_qat.py
    manifest = export_bundle(model, out, ExportParams(num_rois=8, int8_fine_tune_steps=5), calibration,
                             data_version="abc", model_info={"name": "tiny", "version": "1"})
    return out, manifest, model


def test_the_bundle_holds_both_parts_a_manifest_and_a_clean_dpu_report(bundle):
    out, manifest, _ = bundle
    for part in ("backbone", "box_head"):
        for name in manifest[part]["files"].values():
            assert (out / name).is_file()
    saved = json.loads((out / "manifest.json").read_text())
    assert saved["class_map"] == {"1": "red", "2": "green"} and saved["data_version"] == "abc"
    assert saved["model"]["version"] == "1"
    assert (saved["input"]["height"], saved["input"]["width"]) == (64, 96)
    assert len(saved["anchors"]["cell_anchors"]) == len(saved["anchors"]["grid_sizes"])
    report = json.loads((out / "dpu_report.json").read_text())
    assert report["passed"], [describe(p) for p in report["parts"]]
    assert saved["dpu_report"] == {"file": "dpu_report.json", "passed": True, "violations": 0}


def test_the_edge_runtime_reports_the_unknown_objects_torch_reports(bundle):
    out, manifest, model = bundle
    assert json.loads((out / "manifest.json").read_text())["unknown_rejection"] == model.unknown_rejection
    edge = EdgeDetector(out, "fp32")
    assert edge.unknown_rejection == model.unknown_rejection
    images, _ = _scenes(6, seed=2)
    marked = 0
    for torch_pred, image in zip(predict(model, images), images, strict=True):
        d = edge.detect(image)
        assert len(d.scores) == len(torch_pred["scores"])
        order = np.argsort(-d.scores, kind="stable")
        np.testing.assert_allclose(d.feature_norms[order], torch_pred["feature_norm"].numpy(), rtol=1e-4)
        edge_pred = edge_prediction(d)
        want = label_unknowns(torch_pred, model.unknown_rejection, "report")
        got = label_unknowns(edge_pred, model.unknown_rejection, "report")
        assert sorted(got["scores"][got["unknown"]].tolist()) == pytest.approx(
            sorted(want["scores"][want["unknown"]].tolist()), abs=1e-4)
        marked += int(want["unknown"].sum())
    assert marked > 0


def _body_rule(predictions) -> dict:
    """A body rule whose class means are the detections' own and whose threshold splits their
    distances in two (identity precision): both marks get checked."""
    features = torch.cat([p["body_features"] for p in predictions]).double().numpy()
    labels = torch.cat([p["labels"] for p in predictions]).numpy()
    means = np.stack([features[labels == k].mean(axis=0) if (labels == k).any()
                      else np.zeros(features.shape[1]) for k in (1, 2)])
    body = BodyRule(means, np.eye(features.shape[1]))
    distances = np.sort(body.distances(features, labels))
    middle = len(distances) // 2
    return {"kind": BODY, "threshold": float(distances[middle - 1 : middle + 1].mean()), **body.to_json()}


def test_the_edge_runtime_pools_the_body_features_torch_pools_for_the_body_rule(bundle):
    out, manifest, model = bundle
    assert BODY_TOP in manifest["backbone"]["outputs"] and manifest["body_pool"]["output_size"] == 7
    edge = EdgeDetector(out, "fp32")
    images, _ = _scenes(6, seed=2)
    torch_preds = predict(model, images)
    rule = _body_rule(torch_preds)
    marked = 0
    for torch_pred, image in zip(torch_preds, images, strict=True):
        d = edge.detect(image)
        order = np.argsort(-d.scores, kind="stable")
        np.testing.assert_allclose(d.body_features[order], torch_pred["body_features"].numpy(),
                                   rtol=1e-3, atol=1e-4)
        edge_pred = edge_prediction(d)
        want, got = unknown_mask(torch_pred, rule), unknown_mask(edge_pred, rule)
        assert sorted(edge_pred["scores"][got].tolist()) == pytest.approx(
            sorted(torch_pred["scores"][want].tolist()), abs=1e-4)
        marked += int(want.sum())
    assert marked > 0
    # a bundle exported before the max joined the mean pools the mean alone
    assert manifest["body_pool"]["reduce"] == ["mean", "max"]
    edge.manifest["body_pool"] = {k: v for k, v in manifest["body_pool"].items() if k != "reduce"}
    d, torch_pred = edge.detect(images[0]), torch_preds[0]
    half = torch_pred["body_features"].shape[1] // 2
    np.testing.assert_allclose(d.body_features[np.argsort(-d.scores, kind="stable")],
                               torch_pred["body_features"][:, :half].numpy(), rtol=1e-3, atol=1e-4)


def test_int8_scales_are_symmetric_powers_of_two(bundle):
    out, manifest, _ = bundle
    for part in ("backbone", "box_head"):
        assert check_pow2(out / manifest[part]["files"]["int8"]) == []
        assert manifest["quantization"]["fix_pos"][part]  # fix position per tensor
    assert manifest["quantization"]["per_tensor"] and manifest["quantization"]["symmetric"]


def test_fp32_edge_detections_match_torch_and_int8_runs(bundle):
    out, _, model = bundle
    images, _ = _scenes(6, seed=2)
    reference = _torch_dets(model, images)
    fp32 = _edge_dets(out, "fp32", images)
    report = match_report(reference, fp32, iou_min=0.99, score_tol=1e-3)
    assert report["n_reference"] >= 10
    assert report["match_rate"] == 1.0, report
    assert report["n_candidate"] == report["n_reference"]
    numpy_roi = EdgeDetector(out, "fp32", roi_backend="numpy").detect(images[0])
    np.testing.assert_allclose(numpy_roi.scores, fp32[0][2], atol=1e-5)
    # INT8 mAP50 is not compared here: this untrained model's mAP50 is noise near 0 (INT8 vs FP32
    # moved by 1.5 points between calibration methods); benchmarks.export_speed compares it on
    # trained models. What is checked: INT8 runs end to end, and its conv box head (a plain
    # conv stack) reproduces the FP32 logits on real pooled RoIs.
    assert sum(len(d[2]) for d in _edge_dets(out, "int8", images)) > 0
    pooled = EdgeDetector(out, "fp32").pooled_rois(images[0])
    want, _, _ = EdgeDetector(out, "fp32").run_box_head(pooled)
    got, _, _ = EdgeDetector(out, "int8").run_box_head(pooled)
    # measured: relative error 0.21 (its cls weights are scaled 10x, 16 channels, per-tensor pow2
    # scales from 4 calibration images); the winning class agrees for most RoIs
    assert np.linalg.norm(got - want) / np.linalg.norm(want) < 0.3
    assert (got.argmax(1) == want.argmax(1)).mean() >= 0.8


def test_the_edge_runtime_gives_one_name_a_box_as_torch_does(bundle):
    out, _, model = bundle
    edge = EdgeDetector(out, "fp32")
    assert edge.manifest["detections"]["one_name_iou"] is None  # the model's own: off
    torch.manual_seed(3)
    # near-even logits over crowded RoIs: both classes clear the score floor on the same objects
    logits, deltas = torch.randn(40, 3) * 0.5, torch.randn(40, 12) * 0.1
    rois = torch.tensor([[10.0, 8.0, 40.0, 36.0]]).repeat(40, 1) + torch.rand(40, 4) * 3
    rois[20:] += 40.0  # a second object
    heads = model.roi_heads
    plain = heads.postprocess_with_index(logits, deltas, [rois], [(72, 96)])
    heads.one_name_iou = edge.manifest["detections"]["one_name_iou"] = 0.7
    try:
        boxes, scores, labels, index = (t[0] for t in heads.postprocess_with_index(
            logits, deltas, [rois], [(72, 96)]))
    finally:
        heads.one_name_iou = None
    got = edge.postprocess(logits.numpy(), deltas.numpy(), rois.numpy(), (72, 96))
    assert 0 < len(labels) < len(plain[2][0])
    np.testing.assert_allclose(got[0], boxes.numpy(), atol=1e-4)
    np.testing.assert_array_equal(got[2], labels.numpy())
    np.testing.assert_array_equal(got[3], index.numpy())


def test_a_part_file_that_differs_from_the_manifest_is_refused(bundle, tmp_path):
    out, manifest, _ = bundle
    names = {n for part in ("backbone", "box_head") for n in manifest[part]["files"].values()}
    saved = json.loads((out / "manifest.json").read_text())
    assert set(saved["sha256"]) == names  # every part file, INT8 ones included
    copy = tmp_path / "bundle"
    shutil.copytree(out, copy)
    backbone = manifest["backbone"]["files"]["fp32"]
    shutil.copyfile(copy / manifest["box_head"]["files"]["fp32"], copy / backbone)  # valid ONNX
    with pytest.raises(BundleError, match=rf"{re.escape(backbone)}: sha256 .* differs from the manifest"):
        EdgeDetector(copy, "fp32")
    EdgeDetector(copy, "int8")  # untouched parts still load

    head = manifest["box_head"]["files"]["int8"]
    del saved["sha256"][head]
    (copy / "manifest.json").write_text(json.dumps(saved))
    with pytest.raises(BundleError, match=rf"no sha256 for {re.escape(head)}"):
        EdgeDetector(copy, "int8")
    del saved["sha256"]
    (copy / "manifest.json").write_text(json.dumps(saved))
    with pytest.raises(BundleError, match="no sha256 section.*re-export"):
        EdgeDetector(copy, "int8")


def test_the_mlp_head_is_reported_as_violating(tmp_path):
    model = _model("mlp")
    pooled = torch.zeros(8, model.backbone.out_channels, 7, 7)
    path = export_onnx(BoxHeadPart(model), pooled, tmp_path / "head.onnx", opset=17,
                       input_name="pooled", output_names=["class_logits", "box_deltas"])
    report = check_model(path)
    assert not report["passed"]
    ops = {v["op"] for v in report["violations"]}
    assert {"Gemm", "Flatten"} & ops and "Gemm" in ops
    assert any("graph input/output" == v["op"] and "2-D" in v["rule"] for v in report["violations"])
    assert "Gemm" in describe(report)


def test_bad_input_is_one_clear_error(bundle, tmp_path):
    out, _, model = bundle
    edge = EdgeDetector(out, "fp32")
    with pytest.raises(ValueError, match="larger than the bundle's fixed input"):
        edge.detect(np.zeros((200, 72, 3), np.uint8))  # portrait: too tall once resized
    with pytest.raises(ValueError, match="RGB uint8"):
        edge.detect(np.zeros((72, 96), np.uint8))
    with pytest.raises(BundleError, match="not an export bundle"):
        EdgeDetector(tmp_path)
    with pytest.raises(ValueError, match="at least one image"):
        export_bundle(model, tmp_path / "b", ExportParams(), [], data_version=None, model_info=None)


def test_the_edge_runtime_runs_where_torch_cannot_be_imported(bundle):
    out, _, _ = bundle
    code = f"""
import sys
class Block:
    def find_spec(self, name, path=None, target=None):
        if name == "torch" or name.startswith("torch.") or name.startswith("torchvision"):
            raise ImportError("torch is blocked on the edge")
sys.meta_path.insert(0, Block())
import numpy as np
from ml.edge import EdgeDetector
d = EdgeDetector({str(out)!r}, "int8").detect(np.full((72, 96, 3), 200, np.uint8))
assert "torch" not in sys.modules
print("ok", len(d.scores))
"""
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr[-2000:]
    assert done.stdout.startswith("ok")
