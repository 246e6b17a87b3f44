"""Magnitude threshold fitting and rejection; the t-SNE embedding and figure."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch

from ml.config import LossParams
from ml.openset.heads import build_open_set_detector
from ml.openset.rejection import (
    fit_magnitude_threshold,
    fit_rejection_rule,
    label_unknowns,
    reject_by_magnitude,
)
from ml.openset.tsne import NONE, object_embeddings, tsne_figure

BOX = [10.0, 10.0, 50.0, 50.0]
OTHER = [100.0, 100.0, 140.0, 140.0]


def _pred(boxes, labels, scores, norms):
    return {"boxes": torch.tensor(boxes).reshape(-1, 4), "labels": torch.tensor(labels),
            "scores": torch.tensor(scores), "feature_norm": torch.tensor(norms)}


def test_threshold_is_the_quantile_over_training_true_positives():
    target = {"boxes": torch.tensor([BOX]), "labels": torch.tensor([1])}
    preds = [_pred([BOX] * 5 + [OTHER], [1, 1, 1, 1, 2, 1], [0.9, 0.9, 0.9, 0.9, 0.9, 0.9],
                   [10.0, 20.0, 30.0, 40.0, 1.0, 2.0]) for _ in range(1)]
    # TPs: the four class-1 boxes on BOX (wrong class and wrong place excluded): norms 10..40
    assert fit_magnitude_threshold(preds, [target], quantile=0.0) == pytest.approx(10.0)
    assert fit_magnitude_threshold(preds, [target], quantile=0.5) == pytest.approx(25.0)
    low = [_pred([BOX], [1], [0.3], [5.0])]
    assert fit_magnitude_threshold(low, [target]) == 0.0  # no TP at score >= 0.5
    with pytest.raises(ValueError, match="quantile"):
        fit_magnitude_threshold(preds, [target], quantile=1.0)


def test_the_rule_kept_with_a_model_names_its_fit():
    target = {"boxes": torch.tensor([BOX]), "labels": torch.tensor([1])}
    preds = [_pred([BOX] * 4, [1] * 4, [0.9] * 4, [10.0, 20.0, 30.0, 40.0])]
    rule = fit_rejection_rule(preds, [target], "1 test image", quantile=0.5)
    assert rule == {"threshold": pytest.approx(25.0), "quantile": 0.5, "true_positives": 4,
                    "fitted_on": "1 test image"}
    assert fit_rejection_rule([_pred([OTHER], [1], [0.9], [5.0])], [target], "x") is None  # no TP


def test_unknowns_are_reported_once_per_object_dropped_or_left_alone():
    # BOX is weak (norm 2) and scored for two classes; OTHER is a known object (norm 9)
    near = [12.0, 11.0, 50.0, 52.0]  # the second class's box on the same object (IoU > 0.5)
    pred = {**_pred([BOX, near, OTHER], [1, 2, 1], [0.6, 0.9, 0.8], [2.0, 2.0, 9.0]),
            "class_names": ["a", "b", "a"]}
    report = label_unknowns(pred, 5.0, "report")
    assert report["scores"].tolist() == pytest.approx([0.9, 0.8])  # the object once, its best score
    assert report["unknown"].tolist() == [True, False] and report["class_names"] == ["b", "a"]
    drop = label_unknowns(pred, 5.0, "drop")
    assert drop["scores"].tolist() == pytest.approx([0.8]) and drop["unknown"].tolist() == [False]
    for off in (label_unknowns(pred, 5.0, "off"), label_unknowns(pred, None, "report")):
        assert len(off["scores"]) == 3 and not off["unknown"].any()
    with pytest.raises(ValueError, match="unknown mode"):
        label_unknowns(pred, 5.0, "hide")


def test_rejection_drops_small_magnitudes_only():
    kept = reject_by_magnitude([_pred([BOX, OTHER], [1, 2], [0.9, 0.95], [3.0, 0.5])], 1.0)[0]
    assert kept["labels"].tolist() == [1] and kept["feature_norm"].tolist() == [3.0]


def test_object_embeddings_and_figure(tiny_params):
    model = build_open_set_detector(["apple", "lime"], tiny_params, LossParams(kind="objectosphere"))
    g = torch.Generator().manual_seed(0)
    items = [(torch.rand(3, 64, 80, generator=g), torch.tensor([BOX, [5.0, 5.0, 30.0, 60.0]]),
              ["apple", "kiwi"]) for _ in range(4)]
    features, true, pred, norms = object_embeddings(model, items, score_threshold=0.99)
    assert features.shape == (8, 16) and len(true) == len(pred) == 8
    assert set(pred) == {NONE}  # an untrained 2-class model is never 99 % sure
    assert np.allclose(norms, np.linalg.norm(features, axis=1))
    fig = tsne_figure(features, true, pred, "test")
    assert len(fig.axes[0].collections) >= 2
    plt.close(fig)
    with pytest.raises(ValueError, match="at least 5 points"):
        tsne_figure(features[:3], true[:3], pred[:3], "too few")
