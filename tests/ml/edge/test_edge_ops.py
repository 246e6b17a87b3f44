"""The numpy CPU part against the torchvision operations it re-states."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import torch
import torch.nn.functional as F
from torchvision.models.detection._utils import BoxCoder
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.image_list import ImageList
from torchvision.ops import batched_nms, nms, roi_align
from torchvision.ops.poolers import LevelMapper

from ml.edge import ops


def _boxes(rng, n, size=100.0):
    xy = rng.uniform(0, size, (n, 2))
    wh = rng.uniform(2, size / 2, (n, 2))
    return np.concatenate([xy, xy + wh], 1).astype(np.float32)


def test_nms_and_batched_nms_keep_what_torchvision_keeps():
    rng = np.random.default_rng(0)
    boxes, scores = _boxes(rng, 300), rng.random(300).astype(np.float32)
    groups = rng.integers(0, 4, 300)
    for thr in (0.3, 0.7):
        want = nms(torch.from_numpy(boxes), torch.from_numpy(scores), thr).numpy()
        np.testing.assert_array_equal(ops.nms(boxes, scores, thr), want)
        want = batched_nms(torch.from_numpy(boxes), torch.from_numpy(scores), torch.from_numpy(groups), thr)
        np.testing.assert_array_equal(ops.batched_nms(boxes, scores, groups, thr), want.numpy())
    assert ops.batched_nms(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros(0), 0.5).size == 0


def test_roi_align_matches_torchvision_inside_and_across_the_border():
    rng = np.random.default_rng(1)
    feature = rng.standard_normal((1, 8, 13, 17)).astype(np.float32)
    edge_cases = [[-30, -20, 10, 5], [120, 90, 200, 160], [5, 5, 5.5, 5.5]]
    rois = np.concatenate([_boxes(rng, 40, 140.0), edge_cases])
    rois = rois.astype(np.float32)
    want = roi_align(torch.from_numpy(feature), [torch.from_numpy(rois)], 7, 1 / 8, 2, aligned=False)
    got = ops.roi_align(feature[0].transpose(1, 2, 0), rois, 7, 1 / 8, 2)
    np.testing.assert_allclose(got, want.numpy(), atol=1e-5)
    session = ort.InferenceSession(ops.roi_align_model(7, 1 / 8, 2), providers=["CPUExecutionProvider"])
    got = session.run(None, {"x": feature, "rois": rois, "batch": np.zeros(len(rois), np.int64)})[0]
    np.testing.assert_allclose(got, want.numpy(), atol=1e-5)
    # aligned=True (the unknown-object rule's body pooling), small RoIs included
    want = roi_align(torch.from_numpy(feature), [torch.from_numpy(rois)], 7, 1 / 32, 2, aligned=True)
    got = ops.roi_align(feature[0].transpose(1, 2, 0), rois, 7, 1 / 32, 2, aligned=True)
    np.testing.assert_allclose(got, want.numpy(), atol=1e-5)


def test_box_decoding_clipping_and_levels_match_torchvision():
    rng = np.random.default_rng(2)
    boxes = _boxes(rng, 50)
    deltas = (rng.standard_normal((50, 12)) * 2).astype(np.float32)
    deltas[0, 2] = 10.0  # beyond the exp clamp
    for weights in ((1.0, 1.0, 1.0, 1.0), (10.0, 10.0, 5.0, 5.0)):
        want = BoxCoder(weights).decode_single(torch.from_numpy(deltas), torch.from_numpy(boxes))
        got = ops.decode_boxes(deltas, boxes, weights)
        np.testing.assert_allclose(got.reshape(50, -1), want.numpy(), rtol=1e-5, atol=1e-3)
    clipped = ops.clip_boxes(boxes * 2 - 20, (60, 80))
    assert clipped[:, 0::2].max() <= 80 and clipped.min() >= 0 and clipped[:, 1::2].max() <= 60
    mapper = LevelMapper(3, 5)
    np.testing.assert_array_equal(ops.roi_levels(boxes * 5, 3, 5),
                                  mapper([torch.from_numpy(boxes * 5)]).numpy())


def test_anchors_match_torchvision_anchor_generator():
    gen = AnchorGenerator(sizes=((16,), (32,)), aspect_ratios=((0.5, 1.0, 2.0),) * 2)
    images = ImageList(torch.zeros(1, 3, 64, 96), [(64, 90)])
    maps = [torch.zeros(1, 4, 8, 12), torch.zeros(1, 4, 4, 6)]
    want = gen(images, maps)[0].numpy()
    got = np.concatenate([ops.grid_anchors(c.numpy(), tuple(m.shape[-2:]),
                                           (64 // m.shape[2], 96 // m.shape[3]))
                          for c, m in zip(gen.cell_anchors, maps, strict=True)])
    np.testing.assert_array_equal(got, want)


def test_bilinear_resize_matches_interpolate():
    rng = np.random.default_rng(3)
    image = rng.random((3, 72, 96)).astype(np.float32)
    scale = min(64 / 72, 96 / 96 * 0.7)
    want = F.interpolate(torch.from_numpy(image)[None], scale_factor=scale, mode="bilinear",
                         recompute_scale_factor=True, align_corners=False)[0].numpy()
    got = ops.resize_bilinear(image, *want.shape[1:])
    np.testing.assert_allclose(got, want, atol=1e-5)
