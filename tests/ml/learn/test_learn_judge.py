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
