"""Quantization-aware fine-tuning: the folded weights land on the DPU's int8 grid, the export
quantizes them without loss, and the model it started from is left alone."""

from __future__ import annotations

import copy

import numpy as np
import onnx
import pytest
import torch
from onnx import numpy_helper
from torch import nn

from ml.config import ExportParams
from ml.detector import build_detector
from ml.detector.backbones import build_backbone
from ml.edge import EdgeDetector
from ml.export import export_bundle
from ml.export.qat import conv_norm_pairs, fine_tune_for_int8, grid_scale, norm_scale
from ml.export.quantize import INT8_RANGE
from tests.ml.detector.detector_params import tiny_params

CLASSES = ["red", "green"]


def _images(n: int, seed: int) -> list[np.ndarray]:
    rng = np.random.default_rng(seed)
    images = []
    for _ in range(n):
        im = rng.integers(120, 255, (72, 96, 3), dtype=np.uint8)
        x, y = rng.integers(0, 60, 2)
        im[y:y + 20, x:x + 30] = (200, 30, 30)
        images.append(im)
    return images


@pytest.fixture(scope="module")
def model():
    torch.manual_seed(0)
    return build_detector(CLASSES, tiny_params()).eval()


def _off_grid(weight: torch.Tensor) -> float:
    """How far (in grid steps) the weight is from its power-of-two int8 grid."""
    scale = grid_scale(weight)
    steps = weight.detach().double() / scale
    inside = steps.clamp(*INT8_RANGE)
    return float((steps - inside.round()).abs().max())


def test_every_lite0_convolution_finds_the_batchnorm_after_it():
    body = build_backbone("efficientnet_lite0_fpn", pretrained=True).body.body
    pairs = conv_norm_pairs(body)
    assert len(pairs) == sum(isinstance(m, nn.Conv2d) for m in body.modules())
    assert all(norm is not None and norm.weight.numel() == conv.out_channels for conv, norm in pairs)


def test_the_fine_tuned_copy_has_folded_weights_on_the_grid_and_the_original_is_unchanged(model):
    before = {k: v.clone() for k, v in model.state_dict().items()}
    tuned, facts = fine_tune_for_int8(model, _images(4, seed=1), steps=0)
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())
    assert facts["convolutions"] == len(conv_norm_pairs(model.backbone))
    off = []
    for conv, norm in conv_norm_pairs(tuned.backbone):
        fold = torch.ones(conv.out_channels) if norm is None else norm_scale(norm)
        off.append(_off_grid(conv.weight * fold.reshape(-1, 1, 1, 1)))
    assert max(off) < 1e-3
    # the original's own weights are not on the grid: the rounding did something
    assert max(_off_grid(conv.weight) for conv, _ in conv_norm_pairs(model.backbone)) > 0.1


def test_distillation_brings_the_copys_maps_towards_the_original(model):
    images = _images(4, seed=2)
    _, facts = fine_tune_for_int8(model, images, steps=15)
    assert facts["steps"] == 15 and facts["loss_last"] < 0.5 * facts["loss_first"]


def test_no_images_is_refused(model):
    with pytest.raises(ValueError, match="at least one image"):
        fine_tune_for_int8(model, [], steps=1)


def _weight_error_in_grid_steps(path, skip: str) -> dict[str, float]:
    """Per Conv weight of the QDQ graph at ``path`` (not under ``skip``): max |W - dq(q(W))| / s."""
    graph = onnx.load(str(path)).graph
    inits = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    producers = {out: n for n in graph.node for out in n.output}
    errors = {}
    for conv in (n for n in graph.node if n.op_type == "Conv" and skip not in n.name):
        dq = producers[conv.input[1]]
        q = producers[dq.input[0]]
        weight, scale = inits[q.input[0]].astype(np.float64), float(inits[q.input[1]])
        on_grid = np.clip(np.round(weight / scale), *INT8_RANGE) * scale
        errors[conv.name] = float(np.abs(on_grid - weight).max() / scale)
    return errors


def test_the_bundles_int8_body_and_fpn_weights_quantize_without_loss(model, tmp_path):
    calibration = _images(3, seed=3)
    model = copy.deepcopy(model)
    model.unknown_rejection = {"threshold": 1e9, "quantile": 0.05, "true_positives": 1, "fitted_on": "test"}
    manifest = export_bundle(model, tmp_path / "tuned", ExportParams(num_rois=8, int8_fine_tune_steps=3),
                             calibration, data_version=None, model_info=None)
    assert manifest["quantization"]["fine_tune"]["convolutions"] > 0
    tuned = _weight_error_in_grid_steps(tmp_path / "tuned" / "backbone_rpn.int8.onnx", skip="rpn_head")
    assert len(tuned) == manifest["quantization"]["fine_tune"]["convolutions"]
    assert max(tuned.values()) < 1e-3
    plain = export_bundle(model, tmp_path / "plain", ExportParams(num_rois=8, int8_fine_tune_steps=0),
                          calibration, data_version=None, model_info=None)
    assert plain["quantization"]["fine_tune"] is None
    plain_errors = _weight_error_in_grid_steps(tmp_path / "plain" / "backbone_rpn.int8.onnx", "rpn_head")
    assert max(plain_errors.values()) > 0.1
    # the unknown-object rule runs at INT8 on fine-tuned parts only
    assert EdgeDetector(tmp_path / "tuned", "int8").unknown_rejection == model.unknown_rejection
    plain_int8 = EdgeDetector(tmp_path / "plain", "int8")
    assert plain_int8.unknown_rejection is None and "not fine-tuned" in plain_int8.unknown_note


def test_a_body_with_trainable_batchnorm_folds_onto_the_grid_too(tmp_path):
    """mobilenet_v3 from scratch: torch BatchNorm2d (eval mode) instead of the frozen kind."""
    torch.manual_seed(0)
    model = build_detector(CLASSES, tiny_params(backbone="mobilenet_v3_large_fpn")).eval()
    manifest = export_bundle(model, tmp_path / "b", ExportParams(num_rois=8, int8_fine_tune_steps=2),
                             _images(3, seed=4), data_version=None, model_info=None)
    errors = _weight_error_in_grid_steps(tmp_path / "b" / "backbone_rpn.int8.onnx", "rpn_head")
    assert len(errors) == manifest["quantization"]["fine_tune"]["convolutions"] > 50
    assert max(errors.values()) < 1e-3
