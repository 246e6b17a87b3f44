"""A tiny detector trained from scratch learns a trivially easy two-class set."""

from __future__ import annotations

import hashlib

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


def test_training_on_cached_body_maps_learns_what_training_on_pixels_does(tmp_path):
    """Frozen body, no augmentation: the same steps from maps reach the same weights (up to
    the kernels' last bits: the body ran per image for the cache, per batch without it)."""
    from ml.detector.feature_cache import FeatureSource, FeatureStore
    from ml.learn.freeze import KeepFrozenInEval, freeze

    root = tmp_path / "data"
    manifest = make_shapes(root, per_class=3, size=(96, 64))
    manifest["sha256"] = [hashlib.sha256(i.encode()).hexdigest() for i in manifest["image"]]
    params = tiny_train_params(max_steps=4, hflip=0.0, time_budget_s=600.0)
    trained = []
    for cached in (False, True):
        model = build_detector(CLASSES, tiny_model_params(backbone="efficientnet_lite0_fpn"))
        hooks = [KeepFrozenInEval(freeze(model, "backbone"))]
        source = None
        if cached:
            store = FeatureStore(model, tmp_path / "features")
            source = FeatureSource(store, dict(zip(manifest["image"], manifest["sha256"], strict=True)))
        result = train_detector(model, manifest, root, params, out_dir=tmp_path / f"out{cached}",
                                hooks=hooks, features=source)
        assert result.steps == 4
        trained.append(model.state_dict())
    assert store.stats["computed"] == manifest["image"].nunique()  # each image's maps once
    for name, weight in trained[0].items():
        torch.testing.assert_close(trained[1][name], weight, atol=1e-4, rtol=1e-3, msg=name)
