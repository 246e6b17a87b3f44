"""Unknown-object rules (magnitude, body distance): fitting and rejection; the t-SNE embedding
and figure."""

from __future__ import annotations

import matplotlib.pyplot as plt
import numpy as np
import pytest
import torch

from ml.config import EvaluateParams, LossParams
from ml.openset.heads import build_open_set_detector
from ml.openset.rejection import (
    BODY,
    NORM,
    BodyRule,
    class_scales,
    extend_body_rule,
    fit_magnitude_threshold,
    fit_rejection_rule,
    fit_rule,
    held_out_distances,
    label_unknowns,
    reject_by_magnitude,
    rule_facts,
    unknown_mask,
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
    rule = {"threshold": 5.0}  # the ||F|| rule (no kind)
    report = label_unknowns(pred, rule, "report")
    assert report["scores"].tolist() == pytest.approx([0.9, 0.8])  # the object once, its best score
    assert report["unknown"].tolist() == [True, False] and report["class_names"] == ["b", "a"]
    drop = label_unknowns(pred, rule, "drop")
    assert drop["scores"].tolist() == pytest.approx([0.8]) and drop["unknown"].tolist() == [False]
    for off in (label_unknowns(pred, rule, "off"), label_unknowns(pred, None, "report")):
        assert len(off["scores"]) == 3 and not off["unknown"].any()
    with pytest.raises(ValueError, match="unknown mode"):
        label_unknowns(pred, rule, "hide")


def _body_data(n_per_class=12, channels=6, seed=0):
    """Two classes' true positives: body features around two means, one per image."""
    rng = np.random.default_rng(seed)
    means = {1: np.full(channels, 2.0), 2: np.full(channels, -2.0)}
    preds, targets = [], []
    for label in (1, 2):
        for _ in range(n_per_class):
            feature = means[label] + rng.normal(0, 0.3, channels)
            preds.append({**_pred([BOX], [label], [0.9], [10.0]),
                          "body_features": torch.tensor(feature[None], dtype=torch.float32)})
            targets.append({"boxes": torch.tensor([BOX]), "labels": torch.tensor([label])})
    return preds, targets, means


def test_the_body_rule_is_fitted_on_held_out_distances_and_travels_as_json():
    preds, targets, means = _body_data()
    rule = fit_rule(preds, targets, 2, "24 images", EvaluateParams(unknown_quantile=0.1))
    assert rule["kind"] == BODY and rule["true_positives"] == 24 and rule["fitted_on"] == "24 images"
    body = BodyRule.from_json(rule)
    np.testing.assert_allclose(body.means, np.stack([means[1], means[2]]), atol=0.3)
    features = np.concatenate([p["body_features"].numpy() for p in preds]).astype(np.float64)
    labels = np.array([int(p["labels"]) for p in preds])
    held = held_out_distances(features, labels, 2)
    # a fitted item is nearer its own mean than an item the fit did not see
    assert np.median(held) > np.median(BodyRule(body.means, body.precision).distances(features, labels))
    # a threshold per class: each class's held-out distances over their median
    scales = class_scales(held, labels, 2)
    np.testing.assert_allclose(body.scales, [np.median(held[labels == c]) for c in (1, 2)], rtol=1e-6)
    assert rule["threshold"] == pytest.approx(np.quantile(held / scales[labels - 1], 0.9), rel=1e-6)
    one = fit_rule(preds, targets, 2, "24 images", EvaluateParams(unknown_quantile=0.1,
                                                                    unknown_per_class_threshold=False))
    assert "scales" not in one and one["threshold"] == pytest.approx(np.quantile(held, 0.9), rel=1e-6)
    facts = rule_facts(rule)
    assert not {"precision", "means", "scales"} & set(facts) and facts["threshold"] == rule["threshold"]


def test_the_body_rule_calls_a_far_object_unknown_and_a_near_one_known():
    preds, targets, means = _body_data()
    rule = fit_rule(preds, targets, 2, "x", EvaluateParams())
    near, far = means[1] + 0.1, -means[1]  # far: class 2's look, scored as class 1
    pred = {**_pred([BOX, OTHER], [1, 1], [0.9, 0.9], [10.0, 10.0]),
            "body_features": torch.tensor(np.stack([near, far]), dtype=torch.float32)}
    assert unknown_mask(pred, rule).tolist() == [False, True]
    assert unknown_mask({**pred, "labels": torch.tensor([1, 3])}, rule).tolist() == [False, False]  # no mean
    no_body = {k: v for k, v in pred.items() if k != "body_features"}
    assert not unknown_mask(no_body, rule).any()  # nothing to judge by


def test_a_rule_fitted_on_the_averaged_map_alone_reads_the_mean_half_of_todays_features():
    preds, targets, means = _body_data()
    rule = fit_rule(preds, targets, 2, "x", EvaluateParams())  # 6 channels: an averaged-map rule
    near, far = means[1] + 0.1, -means[1]
    maxed = np.full(6, 100.0)  # today's second half (the max): not what this rule was fitted on
    pred = {**_pred([BOX, OTHER], [1, 1], [0.9, 0.9], [10.0, 10.0]),
            "body_features": torch.tensor(np.stack([np.r_[near, maxed], np.r_[far, maxed]]),
                                          dtype=torch.float32)}
    assert unknown_mask(pred, rule).tolist() == [False, True]
    new_class = {**_pred([BOX], [3], [0.9], [10.0]),
                 "body_features": torch.tensor(np.r_[near, maxed][None], dtype=torch.float32)}
    target = {"boxes": torch.tensor([BOX]), "labels": torch.tensor([3])}
    extended = extend_body_rule(rule, [new_class], [target], 3, "gate")
    np.testing.assert_allclose(BodyRule.from_json(extended).means[2], near, rtol=1e-6)


def test_the_threshold_is_per_class_scaled_to_each_classs_spread():
    rng = np.random.default_rng(1)
    preds, targets = [], []
    for label, spread, centre in ((1, 0.2, 2.0), (2, 1.0, -2.0)):  # class 1 tight, class 2 wide
        for _ in range(40):
            feature = np.full(6, centre) + rng.normal(0, spread, 6)
            preds.append({**_pred([BOX], [label], [0.9], [10.0]),
                          "body_features": torch.tensor(feature[None], dtype=torch.float32)})
            targets.append({"boxes": torch.tensor([BOX]), "labels": torch.tensor([label])})
    rule = fit_rule(preds, targets, 2, "x", EvaluateParams())
    body = BodyRule.from_json(rule)
    assert body.scales[0] < body.scales[1] / 5
    # the same offset from each class's mean: too far for the tight class, usual for the wide one
    offset = np.array([0.8, -0.8, 0.8, -0.8, 0.8, -0.8])
    pred = {**_pred([BOX, OTHER], [1, 2], [0.9, 0.9], [10.0, 10.0]),
            "body_features": torch.tensor(np.stack([body.means[0] + offset, body.means[1] + offset]),
                                          dtype=torch.float32)}
    assert unknown_mask(pred, rule).tolist() == [True, False]
    one = fit_rule(preds, targets, 2, "x", EvaluateParams(unknown_per_class_threshold=False))
    assert unknown_mask(pred, one)[0] == unknown_mask(pred, one)[1]  # one threshold: alike


def test_too_few_true_positives_or_no_body_features_give_the_norm_rule():
    preds, targets, _ = _body_data(n_per_class=3)
    rule = fit_rule(preds, targets, 2, "x", EvaluateParams())
    assert rule.get("kind", NORM) == NORM and rule["true_positives"] == 6
    preds, targets, _ = _body_data()
    plain = [{k: v for k, v in p.items() if k != "body_features"} for p in preds]
    assert "kind" not in fit_rule(plain, targets, 2, "x", EvaluateParams())
    assert "kind" not in fit_rule(preds, targets, 2, "x", EvaluateParams(unknown_rule="norm"))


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


def test_a_champions_body_rule_is_extended_by_the_new_class_mean():
    preds, targets, means = _body_data()
    rule = fit_rule(preds, targets, 2, "24 train images", EvaluateParams())
    new_view = np.full(6, 5.0)

    def seen(label, feature):
        return {**_pred([BOX], [label], [0.9], [10.0]),
                "body_features": torch.tensor(feature[None], dtype=torch.float32)}

    gate = [seen(3, new_view), seen(1, means[1] + 9)]  # an old class's view adds nothing
    gate_targets = [{"boxes": torch.tensor([BOX]), "labels": torch.tensor([3])},
                    {"boxes": torch.tensor([BOX]), "labels": torch.tensor([1])}]
    grown = extend_body_rule(rule, gate, gate_targets, 3, "2 gate images")
    old, new = BodyRule.from_json(rule), BodyRule.from_json(grown)
    np.testing.assert_array_equal(new.means[:2], old.means)  # the old classes' maps did not change
    np.testing.assert_allclose(new.means[2], new_view, rtol=1e-6)
    np.testing.assert_array_equal(new.precision, old.precision)
    assert grown["threshold"] == rule["threshold"] and grown["true_positives"] == rule["true_positives"] + 1
    assert "new classes: 1 true positives on 2 gate images" in grown["fitted_on"]
    assert not unknown_mask(gate[0], grown).any()  # the new class at its own mean is known
    # one true positive is too few for its own scale: the old classes' median
    np.testing.assert_array_equal(new.scales[:2], old.scales)
    assert new.scales[2] == pytest.approx(np.median(old.scales), rel=1e-6)
    # with enough views the new class's scale is its own held-out median distance
    rng = np.random.default_rng(3)
    views = [seen(3, new_view + rng.normal(0, 2.0, 6)) for _ in range(12)]
    view_targets = [{"boxes": torch.tensor([BOX]), "labels": torch.tensor([3])}] * 12
    wide = BodyRule.from_json(extend_body_rule(rule, views, view_targets, 3, "12 gate images"))
    assert wide.scales[2] > 10 * np.median(old.scales)  # spread 2.0 against the old classes' 0.3
