"""The gate in both directions, on real (tiny) trained models: the champion's own weights put up
as a candidate are never refused, a naive fine-tune without replay still is; and on made-up
detections, a drop of a box or two on a gate of 40 is within the gate's noise, a drop of many
is not."""

from __future__ import annotations

import pytest
import torch

from ml.config import EvaluateParams, RegistryParams
from tests.ml.engine.engine_shapes import CLASSES, make_shapes, tiny_model_params, tiny_train_params


@pytest.fixture(scope="module")
def shapes_champion(tmp_path_factory):
    """A tiny detector trained on discs and squares (~10 s), its data root and a manifest whose
    test split has discs, squares and triangles (the new object)."""
    from ml.detector import build_detector
    from ml.engine import train_detector

    root = tmp_path_factory.mktemp("shapes")
    train = make_shapes(root, per_class=0, pairs=8, size=(96, 64), splits=("train",), backgrounds=0)
    test = make_shapes(root / "t", per_class=6, size=(96, 64), splits=("test",), backgrounds=0, seed=1)
    new = make_shapes(root / "n", per_class=10, classes=("triangle",), size=(96, 64),
                      splits=("train", "test"), backgrounds=0, seed=2)
    test["image"] = "t/" + test["image"]
    new["image"] = "n/" + new["image"]
    torch.manual_seed(0)
    model = build_detector(CLASSES, tiny_model_params(
        backbone="resnet18_fpn", trainable_backbone_layers=0, head_channels=64, min_size=64,
        max_size=96, box_batch_size_per_image=8, rpn_batch_size_per_image=32))
    train_detector(model, train, root, tiny_train_params(max_steps=24, time_budget_s=600.0, lr=0.02),
                   out_dir=root / "out")
    import pandas as pd

    return model, root, pd.concat([train, test, new], ignore_index=True)


def _gate(manifest):
    return sorted(set(manifest.loc[manifest["split"] == "test", "image"]))


@pytest.mark.slow
def test_the_champions_own_weights_are_never_refused(shapes_champion):
    import copy

    from ml.learn.judge import judge

    champion, root, manifest = shapes_champion
    candidate = copy.deepcopy(champion)
    verdict = judge(candidate, champion, manifest, _gate(manifest), root, EvaluateParams(score_threshold=0.3),
                    RegistryParams(max_old_class_drop=0.0), [])
    assert verdict.gate.passed, verdict.gate.describe()
    assert verdict.gate.certainty == 1.0
    old = verdict.table[verdict.table["status"] == "old"]
    assert (old["drop"] == 0).all() and (old["ci_low"] == 0).all(), old


@pytest.mark.slow
def test_a_naive_fine_tune_without_replay_is_refused(shapes_champion):
    from ml.detector.model import add_class
    from ml.engine import train_detector
    from ml.learn.judge import judge

    champion, root, manifest = shapes_champion
    assert champion.classes == CLASSES
    candidate = add_class(champion, "triangle")
    triangles = manifest[(manifest["class_name"] == "triangle")]
    torch.manual_seed(0)
    train_detector(candidate, triangles, root, tiny_train_params(max_steps=30, time_budget_s=600.0, lr=0.02),
                   out_dir=root / "naive")
    verdict = judge(candidate, champion, manifest, _gate(manifest), root, EvaluateParams(score_threshold=0.3),
                    RegistryParams(new_class_min_ap50=0.0), ["triangle"])
    assert not verdict.gate.passed
    assert any(r.startswith("old class") and "confidence" in r for r in verdict.gate.reasons), \
        verdict.gate.reasons
    assert verdict.gate.certainty is not None and verdict.gate.certainty >= 0.9


def _gate_of_boxes(lost: int, n: int = 40):
    """``n`` images of one box each; the champion finds all, the candidate loses ``lost``."""
    box = torch.tensor([[10.0, 10.0, 50.0, 50.0]])
    none = {"boxes": torch.zeros(0, 4), "labels": torch.zeros(0, dtype=torch.long),
            "scores": torch.zeros(0)}
    found = {"boxes": box, "labels": torch.tensor([1]), "scores": torch.tensor([0.9])}
    targets = [{"boxes": box, "labels": torch.tensor([1])} for _ in range(n)]
    return [found] * n, [none] * lost + [found] * (n - lost), targets


@pytest.mark.parametrize(("lost", "min_pass_share", "refused"),
                         [(1, 0.0, False), (2, 0.0, False), (12, 0.0, True), (1, 0.5, True)])
def test_a_drop_is_refused_only_beyond_the_gates_noise(lost, min_pass_share, refused):
    """The bars alone (``min_pass_share`` 0) refuse a class only beyond the gate's noise: one or
    two boxes lost of forty pass, twelve do not. With the default 0.5, one lost box (2.5 points
    over a 2-point bar) is held back all the same: it meets the bar in about a third of the
    draws, and a pass must hold in most of them."""
    import numpy as np
    import pandas as pd

    from ml.gates import forgetting_table, learn_gate, meets_bars
    from ml.learn.paired_ap import bootstrap_ap, resample_weights

    champion, candidate, targets = _gate_of_boxes(lost)
    weights = resample_weights(len(targets), 1000)
    drops = bootstrap_ap(champion, targets, ["cup"], weights)["cup"] - \
        bootstrap_ap(candidate, targets, ["cup"], weights)["cup"]
    point = lost / len(targets)
    gates = RegistryParams(max_old_class_drop=0.02, gate_confidence=0.9, min_pass_share=min_pass_share)
    table = forgetting_table({"cup": 1.0 - point}, {"cup": 1.0}, []).assign(
        ci_low=[float(np.quantile(drops, 0.1))], ci_high=[float(np.quantile(drops, 0.9))])
    verdict = learn_gate(table, gates, pass_share=float(meets_bars(table, {"cup": drops}, gates).mean()))
    assert point > gates.max_old_class_drop  # the point figure alone would refuse every one
    assert verdict.passed is not refused, verdict.describe()
    assert 0.0 <= verdict.certainty <= 1.0
    assert isinstance(table, pd.DataFrame)
