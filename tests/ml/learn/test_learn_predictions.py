"""A version's gate detections kept between registrations."""

from __future__ import annotations

import torch

from ml.learn.predictions import PredictionCache


def test_prediction_cache_round_trip(tmp_path):
    cache = PredictionCache(tmp_path, "det", "3")
    cache.store(["apple"], {"x.jpg": {"boxes": torch.tensor([[1.0, 2.0, 3.0, 4.0]]),
                                      "labels": torch.tensor([1]), "scores": torch.tensor([0.9])}})
    again = PredictionCache(tmp_path, "det", "3")
    got = again.lookup(["x.jpg", "y.jpg"], ["apple"])
    assert list(got) == ["x.jpg"] and got["x.jpg"]["boxes"].shape == (1, 4)
    assert again.lookup(["x.jpg"], ["apple", "kiwi"]) == {}  # other classes: not comparable
