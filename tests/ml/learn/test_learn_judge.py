"""What the judge counts besides AP50: unknown objects named by known classes."""

from __future__ import annotations

import pytest
import torch


def test_unknown_false_positives_are_counted_on_unknown_only_images():
    import numpy as np

    from ml.engine.data import ImageRecord
    from ml.learn.judge import unknown_fp_counts

    saw = np.array([[10, 10, 50, 50]], np.float32)
    records = [ImageRecord("u.jpg", np.zeros((0, 4), np.float32), np.zeros(0, np.int64), saw, "unknown"),
               ImageRecord("k.jpg", saw.copy(), np.array([1]), group="apple")]

    def preds(score):  # one "apple" on the saw (and on the apple picture)
        one = {"boxes": torch.tensor([[10.0, 10.0, 50.0, 50.0]]), "labels": torch.tensor([1]),
               "scores": torch.tensor([score])}
        return {"u.jpg": one, "k.jpg": one}

    assert unknown_fp_counts(records, preds(0.9), preds(0.5), 1, 0.5) == (0, 1, 1)
    assert unknown_fp_counts(records[1:], preds(0.9), preds(0.9), 1, 0.5) is None


def test_a_candidate_with_the_champions_body_extends_its_rule_and_another_body_refits():
    import numpy as np

    from ml.config import EvaluateParams
    from ml.detector.model import add_class, build_detector
    from ml.learn.judge import candidate_rule
    from ml.openset.rejection import BODY, BodyRule
    from tests.ml.detector.detector_params import tiny_params

    champion = build_detector(["apple", "lime"], tiny_params())
    channels = 8
    champion.unknown_rejection = {"kind": BODY, "threshold": 50.0, "quantile": 0.01, "true_positives": 30,
                                  "fitted_on": "train", **BodyRule(np.zeros((2, channels)),
                                                                   np.eye(channels)).to_json()}
    candidate = add_class(champion, "kiwi")
    box = [10.0, 10.0, 40.0, 40.0]
    g = torch.Generator().manual_seed(0)
    preds = [{"boxes": torch.tensor([box]), "labels": torch.tensor([3]), "scores": torch.tensor([0.9]),
              "body_features": 1 + 0.1 * torch.randn(1, channels, generator=g)} for _ in range(10)]
    targets = [{"boxes": torch.tensor([box]), "labels": torch.tensor([3])} for _ in range(10)]
    kept = candidate_rule(candidate, champion, preds, targets, "gate", EvaluateParams())
    assert kept["threshold"] == 50.0 and BodyRule.from_json(kept).means.shape == (3, channels)
    with torch.no_grad():  # a body trained further: the champion's means no longer hold
        next(candidate.backbone.body.parameters()).add_(1.0)
    refit = candidate_rule(candidate, champion, preds, targets, "gate", EvaluateParams())
    assert refit["threshold"] != 50.0 and refit["true_positives"] == 10


def test_confusions_and_margins_say_which_class_the_new_object_is_taken_for():
    import numpy as np

    from ml.engine.data import ImageRecord
    from ml.learn.judge import confused_pairs, new_class_margins

    box = np.array([[10, 10, 50, 50]], np.float32)
    classes = ["cow", "cup", "horse"]
    records = [ImageRecord(f"h{i}.png", box, np.array([3]), group="horse") for i in range(4)]
    records += [ImageRecord("c.png", box, np.array([1]), group="cow")]
    on_box = torch.tensor([[10.0, 10.0, 50.0, 50.0]] * 2)
    predictions = {f"h{i}.png": {"boxes": on_box, "labels": torch.tensor([3, 1]),
                                 "scores": torch.tensor([0.9, 0.7 if i < 2 else 0.2])} for i in range(4)}
    predictions["c.png"] = {"boxes": on_box[:1], "labels": torch.tensor([1]), "scores": torch.tensor([0.95])}
    pairs = confused_pairs(records, predictions, classes, ["horse"], 0.5, 0.5)
    assert pairs == ({"shown": "horse", "called": "cow", "images": 4, "count": 2, "share": 0.5},)
    margins = new_class_margins(records, predictions, classes, ["horse"], 0.5)
    assert margins["horse"]["views"] == 4 and margins["horse"]["nearest"] == "cow"
    assert margins["horse"]["median"] == pytest.approx(0.45) and margins["horse"]["under_0.5"] == 0.5
