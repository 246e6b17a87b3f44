"""Comparing the edge runtime's detections with torch's: the unknown-object decisions."""

from __future__ import annotations

import numpy as np

from ml.export.verify import unknown_agreement


def _dets(boxes, labels, scores):
    return (np.asarray(boxes, np.float32), np.asarray(labels, np.int64), np.asarray(scores, np.float32))


def test_the_same_detection_with_a_norm_across_the_threshold_disagrees():
    ref = [_dets([[0, 0, 10, 10], [20, 20, 40, 40]], [1, 2], [0.9, 0.6])]
    # the same two detections, a little moved; the rule calls the second unknown on one side only
    cand = [_dets([[0, 0, 10, 11], [20, 21, 40, 40]], [1, 2], [0.88, 0.61])]
    out = unknown_agreement(ref, [np.array([False, False])], cand, [np.array([False, True])])
    assert out["paired"] == 2 and out["agree"] == 1 and out["agree_rate"] == 0.5
    assert out["reference_unknown"] == 0 and out["candidate_unknown"] == 1


def test_a_detection_the_candidate_lacks_or_names_otherwise_counts_against_it():
    ref = [_dets([[0, 0, 10, 10]], [1], [0.9]), _dets([[5, 5, 20, 20]], [1], [0.7])]
    cand = [_dets([[0, 0, 10, 10]], [2], [0.9]), _dets(np.zeros((0, 4)), [], [])]
    out = unknown_agreement(ref, [np.array([True]), np.array([True])], cand,
                            [np.array([True]), np.zeros(0, bool)])
    assert out["n_reference"] == 2 and out["paired"] == 0 and out["agree_rate"] == 0.0


def test_equal_decisions_on_every_paired_detection_agree_fully():
    ref = [_dets([[0, 0, 10, 10], [0, 0, 9, 10]], [1, 1], [0.9, 0.5])]
    out = unknown_agreement(ref, [np.array([True, False])], ref, [np.array([True, False])])
    assert out == {"n_reference": 2, "paired": 2, "agree": 2, "agree_rate": 1.0,
                   "reference_unknown": 1, "candidate_unknown": 1}


def test_only_detections_at_the_operating_score_count():
    ref = [_dets([[0, 0, 10, 10], [30, 30, 40, 40]], [1, 1], [0.9, 0.2])]
    cand = [_dets([[0, 0, 10, 10]], [1], [0.9])]  # the weak one is gone
    out = unknown_agreement(ref, [np.array([False, True])], cand, [np.array([False])], min_score=0.5)
    assert out["n_reference"] == 1 and out["agree_rate"] == 1.0
