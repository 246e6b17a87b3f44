"""A tiny detector trained from scratch learns a trivially easy two-class set."""

from __future__ import annotations

import pytest
import torch
from engine_shapes import CLASSES, make_shapes, tiny_model_params, tiny_train_params

from ml.config import EvaluateParams
from ml.detector import build_detector
from ml.engine import train_detector
from ml.evaluation import evaluate


@pytest.mark.slow
def test_tiny_model_learns_discs_and_squares(tmp_path):
    root = tmp_path / "data"
    # every image shows a red disc and a blue square side by side: many positives per step
    manifest = make_shapes(root, per_class=0, pairs=8, size=(96, 64), splits=("train", "test"),
                           backgrounds=0)
    torch.manual_seed(0)
    # No pretrained weights offline: a random, frozen resnet18 body (its BN statistics
    # still adapt) + trained FPN, RPN and conv head learns fastest on 2 CPU cores.
    model = build_detector(CLASSES, tiny_model_params(
        backbone="resnet18_fpn", trainable_backbone_layers=0, head_channels=64,
        min_size=64, max_size=96, box_batch_size_per_image=8, rpn_batch_size_per_image=32))
    # max_steps decides (deterministic); the budget only guards a hung machine. ~10 s on two
    # idle cores.
    params = tiny_train_params(max_steps=24, time_budget_s=600.0, optimizer="sgd", lr=0.02)
    result = train_detector(model, manifest, root, params, out_dir=tmp_path / "out")
    assert result.stop_reason == "max_steps"
    report = evaluate(model, manifest, root, EvaluateParams(score_threshold=0.3))
    per_class = report.per_class.set_index("class")
    assert report.summary["map50"] > 0.5, report.per_class
    assert (per_class["ap50"] > 0.3).all(), report.per_class
