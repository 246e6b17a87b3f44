"""The two-thread RoIAlign: torchvision's result, bit for bit, split only where it may be."""

from __future__ import annotations

from collections import OrderedDict

import pytest
import torch
from detector_params import tiny_params
from torchvision.ops import MultiScaleRoIAlign

from ml.detector import build_detector, pooling
from ml.detector.pooling import ThreadedMultiScaleRoIAlign, split_point

NAMES = ["0", "1", "2", "3"]


def _maps_and_boxes(counts: list[int], seed: int = 0):
    g = torch.Generator().manual_seed(seed)
    n = len(counts)
    maps = OrderedDict((name, torch.rand(n, 8, 40 >> i, 48 >> i, generator=g))
                       for i, name in enumerate(NAMES))
    boxes = []
    for count in counts:
        corner = torch.rand(count, 2, generator=g) * 250
        boxes.append(torch.cat([corner, corner + 4 + torch.rand(count, 2, generator=g) * 120], 1))
    return maps, boxes, [(320, 384)] * n


@pytest.fixture
def two_threads():
    before = torch.get_num_threads()
    torch.set_num_threads(2)  # the suite runs its workers at one thread each
    yield
    torch.set_num_threads(before)


@pytest.fixture
def splits(monkeypatch):
    """How many times the helper thread was handed a half."""
    handed = []
    real = pooling._helper()

    class Counting:
        def submit(self, *args):
            handed.append(args[1:])
            return real.submit(*args)

    monkeypatch.setattr(pooling, "_helper", lambda: Counting())
    return handed


def _poolers():
    ours = ThreadedMultiScaleRoIAlign(NAMES, 7, 2)
    theirs = MultiScaleRoIAlign(NAMES, 7, 2)
    return ours, theirs


@pytest.mark.parametrize("mode", [torch.no_grad, torch.inference_mode])
def test_an_inference_pools_two_halves_to_torchvisions_tensor(two_threads, splits, mode):
    ours, theirs = _poolers()
    maps, boxes, shapes = _maps_and_boxes([150, 3, 90, 0, 120])
    with mode():
        ours(maps, boxes, shapes)  # the first call sets the levels' scales, unsplit
        assert not splits
        for seed in range(3):
            maps, boxes, shapes = _maps_and_boxes([150, 3, 90, 0, 120], seed)
            assert torch.equal(ours(maps, boxes, shapes), theirs(maps, boxes, shapes))
    assert len(splits) == 3 and all(cut == 2 for cut, _ in splits)  # 153 | 210 boxes


def test_a_training_step_a_single_image_or_one_thread_pools_unsplit(splits, two_threads):
    ours, theirs = _poolers()
    maps, boxes, shapes = _maps_and_boxes([100, 100])
    with torch.no_grad():
        ours(maps, boxes, shapes)
    maps = {k: v.requires_grad_() for k, v in maps.items()}
    pooled = ours(maps, boxes, shapes)  # grad enabled: as torchvision, and differentiable
    assert pooled.requires_grad and torch.equal(pooled, theirs(maps, boxes, shapes))
    with torch.no_grad():
        ours({k: v[:1] for k, v in maps.items()}, boxes[:1], shapes[:1])
        ours(maps, [b[:20] for b in boxes], shapes)  # under MIN_SPLIT_BOXES
        torch.set_num_threads(1)
        ours(maps, boxes, shapes)
    assert not splits


def test_the_split_point_evens_the_boxes_out():
    assert split_point([1, 1]) == 1
    assert split_point([150, 3, 90, 0, 120]) == 2
    assert split_point([10, 0, 0, 10]) in (1, 2, 3)
    assert split_point([100, 1, 1, 1]) == 1


def test_a_detector_detects_the_same_with_either_pooler(two_threads, splits):
    torch.manual_seed(0)
    model = build_detector(["a", "b"], tiny_params(rpn_post_nms_top_n_test=60)).eval()
    assert isinstance(model.roi_heads.box_roi_pool, ThreadedMultiScaleRoIAlign)
    g = torch.Generator().manual_seed(1)
    images = [torch.rand(3, 64, 80, generator=g) for _ in range(4)]
    with torch.inference_mode():
        model(images)
        ours = model(images)
        model.roi_heads.box_roi_pool = MultiScaleRoIAlign(model.roi_heads.box_roi_pool.featmap_names, 7, 2)
        theirs = model(images)
    assert splits
    for a, b in zip(ours, theirs, strict=True):
        assert all(torch.equal(a[k], b[k]) for k in ("boxes", "labels", "scores"))
