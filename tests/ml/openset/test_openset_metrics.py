"""A-OSE, Wilderness Impact and unknown FPs on hand-built detections; in every evaluation."""

from __future__ import annotations

import math

import pytest
import torch

from ml.evaluation import evaluate_predictions
from ml.openset.metrics import open_set_summary, wilderness_impact

APPLE = [10.0, 10.0, 50.0, 50.0]
UNKNOWN = [100.0, 10.0, 140.0, 50.0]
FAR = [200.0, 200.0, 240.0, 240.0]


def _pred(rows):
    boxes, labels, scores = zip(*rows, strict=True) if rows else ((), (), ())
    return {"boxes": torch.tensor(boxes).reshape(-1, 4), "labels": torch.tensor(labels, dtype=torch.long),
            "scores": torch.tensor(scores)}


def _target(known, unknown):
    return {"boxes": torch.tensor([b for b, _ in known]).reshape(-1, 4),
            "labels": torch.tensor([c for _, c in known], dtype=torch.long),
            "unknown_boxes": torch.tensor(unknown).reshape(-1, 4)}


PREDS = [
    _pred([(APPLE, 1, 0.9), (UNKNOWN, 1, 0.95), (UNKNOWN, 3, 0.6), (FAR, 2, 0.99)]),
    _pred([(UNKNOWN, 2, 0.85)]),
]
TARGETS = [_target([(APPLE, 1)], [UNKNOWN]), _target([], [UNKNOWN])]


def test_counts_by_hand():
    s = open_set_summary(PREDS, TARGETS, num_classes=3)
    assert s["a_ose"] == 3  # apple 0.95 + lime 0.6 on image 0's unknown, tomato 0.85 on image 1's
    assert (s["unknown_fp_s50"], s["unknown_fp_s80"], s["unknown_fp_s90"]) == (3, 2, 1)
    assert (s["unknown_obj_s50"], s["unknown_obj_s80"], s["unknown_obj_s90"]) == (2, 2, 1)
    assert s["n_unknown_gt"] == 2


def test_wilderness_impact_by_hand():
    # apple (1 gt): ranks 0.95 (on unknown, FP) then 0.9 (TP): recall 0, 1 -> rank 2 is closest
    # to 0.8 with FP_os = 1, TP + FP = 2. Tomato and lime have no ground truth: left out.
    assert wilderness_impact(PREDS, TARGETS, num_classes=3) == pytest.approx(0.5)
    assert math.isnan(wilderness_impact([_pred([])], [_target([], [])], num_classes=1))


def test_every_evaluation_summary_has_the_open_set_keys():
    report = evaluate_predictions(PREDS, TARGETS, ["apple", "tomato", "lime"], score_threshold=0.5)
    s = report.summary
    assert s["known_map50"] == s["map50"] and s["a_ose"] == 3 and s["unknown_fp_s80"] == 2
    assert s["wi_r80"] == pytest.approx(0.5)
    # the existing keys are untouched
    assert {"map50", "map50_95", "precision", "recall", "unknown_detections"} <= set(s)
    assert "ap50" in report.per_class.columns


def test_mismatched_lengths_are_an_error():
    with pytest.raises(ValueError, match="2 predictions for 1 targets"):
        open_set_summary(PREDS, TARGETS[:1], num_classes=3)


def test_goal_check_states_each_outcome():
    from ml.openset.experiment import goal_check

    def rows(fp_std, fp_intra, map_std, map_intra):
        return [{"loss": "standard", "unknown_fp_s80": fp_std, "known_map50": map_std},
                {"loss": "intraspread_objectosphere", "unknown_fp_s80": fp_intra, "known_map50": map_intra}]

    assert goal_check(rows(10, 5, 0.90, 0.89)).startswith("goal met")
    assert goal_check(rows(10, 6, 0.90, 0.89)).startswith("goal NOT met")
    assert goal_check(rows(10, 2, 0.90, 0.85)).startswith("goal NOT met")
    assert goal_check(rows(0, 0, 0.0, 0.0)).startswith("goal not measurable")
