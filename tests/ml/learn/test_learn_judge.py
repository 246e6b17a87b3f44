"""What the judge counts besides AP50: unknown objects named by known classes."""

from __future__ import annotations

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
