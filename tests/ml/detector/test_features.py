"""The detector run from cached body maps gives what it gives from the pixels."""

from __future__ import annotations

import pytest
import torch

from ml.detector.features import BodyFeatures, body_fingerprint, compute_body_features, supports_features
from ml.detector.model import build_detector
from tests.ml.detector.detector_params import tiny_params


@pytest.fixture(params=["efficientnet_lite0_fpn", "mobilenet_v3_large_fpn"])
def model(request):
    return build_detector(["a", "b"], tiny_params(backbone=request.param, box_score_thresh=0.0))


def _same_shape_images(n: int) -> list[torch.Tensor]:
    g = torch.Generator().manual_seed(3)
    return [torch.rand(3, 72, 96, generator=g) for _ in range(n)]


def test_eval_detections_from_maps_are_the_pixels_detections(model, images):
    model.eval()
    with torch.no_grad():
        # each image alone: the batch of pixels pads nothing, like its stored maps
        expected = [model([im])[0] for im in images]
        maps = compute_body_features(model, images)
        got = [model([m])[0] for m in maps]
    for want, have in zip(expected, got, strict=True):
        assert len(want["boxes"]) > 0
        for key in ("boxes", "scores", "labels"):
            assert torch.equal(want[key], have[key]), key


def test_a_batch_of_maps_and_pixels_mixed_is_the_batch_of_pixels(model):
    images = _same_shape_images(3)
    model.eval()
    with torch.no_grad():
        expected = model(images)
        maps = compute_body_features(model, images)
        mixed = model([maps[0], images[1], maps[2]])
    for want, have in zip(expected, mixed, strict=True):  # the body ran at batch 1 for images[1]:
        torch.testing.assert_close(want["scores"], have["scores"])  # oneDNN kernels differ in
        torch.testing.assert_close(want["boxes"], have["boxes"])  # the last bits by batch size


def test_training_losses_from_maps_are_the_pixels_losses(model):
    """Same seed, same sampled anchors and RoIs: the cached path draws the resize's random
    number too."""
    images = _same_shape_images(2)
    targets = [{"boxes": torch.tensor([[10.0, 12.0, 50.0, 60.0]]), "labels": torch.tensor([1])},
               {"boxes": torch.tensor([[30.0, 5.0, 90.0, 40.0]]), "labels": torch.tensor([2])}]
    model.backbone.body.requires_grad_(False)
    model.train()
    model.backbone.body.eval()
    with torch.no_grad():
        maps = compute_body_features(model, images)
    torch.manual_seed(7)
    from_pixels = model(images, targets)
    torch.manual_seed(7)
    from_maps = model(maps, targets)
    assert from_pixels.keys() == from_maps.keys()
    for key in from_pixels:
        assert torch.equal(from_pixels[key], from_maps[key]), key
    sum(from_maps.values()).backward()  # gradients reach the FPN and the heads
    assert model.backbone.fpn.inner_blocks[0][0].weight.grad is not None


def test_maps_do_not_depend_on_the_batch(model):
    images = _same_shape_images(3) + [torch.rand(3, 64, 64)]
    model.eval()
    with torch.no_grad():
        together = compute_body_features(model, images)
        alone = [compute_body_features(model, [im])[0] for im in images]
    for a, b in zip(together, alone, strict=True):
        assert a.image_size == b.image_size and a.padded_size == b.padded_size
        for x, y in zip(a.maps, b.maps, strict=True):  # equal up to the kernels' rounding
            torch.testing.assert_close(x, y, atol=1e-4, rtol=1e-3)
    assert together[3].original_size == (64, 64)


def test_fingerprint_follows_the_body_and_the_resize_only(model):
    before = body_fingerprint(model)
    with torch.no_grad():
        model.roi_heads.box_predictor.cls_score.weight.add_(1.0)  # heads: maps unchanged
    assert body_fingerprint(model) == before
    with torch.no_grad():
        next(model.backbone.body.parameters()).add_(1e-3)
    assert body_fingerprint(model) != before
    other = build_detector(["a", "b"], tiny_params(min_size=80))
    assert body_fingerprint(other) != body_fingerprint(build_detector(["a", "b"], tiny_params()))


def test_targets_are_needed_in_training(model, images):
    model.train()
    with torch.no_grad():
        maps = compute_body_features(model, images)
    with pytest.raises(ValueError, match="targets"):
        model(maps)


def test_every_fpn_backbone_supports_maps_and_a_plain_body_does_not():
    assert supports_features(build_detector(["a"], tiny_params()))
    assert not supports_features(torch.nn.Linear(2, 2))
    assert isinstance(compute_body_features(build_detector(["a"], tiny_params()).eval(),
                                            [torch.rand(3, 64, 64)])[0], BodyFeatures)


def test_the_body_pool_is_the_mean_then_the_max_of_the_boxs_cells(model, images):
    from torchvision.ops import roi_align

    from ml.detector.features import BODY_POOL, pool_body

    (item,) = compute_body_features(model, images[:1])
    boxes = torch.tensor([[0.0, 0.0, 40.0, 30.0], [10.0, 5.0, 60.0, 60.0]])
    pooled = pool_body(item, boxes)
    top = item.maps[-1]
    cells = roi_align(top[None], [boxes], BODY_POOL[0], top.shape[-1] / item.padded_size[1], BODY_POOL[1],
                      aligned=BODY_POOL[2])
    channels = top.shape[0]
    assert pooled.shape == (2, 2 * channels)
    torch.testing.assert_close(pooled[:, :channels], cells.mean(dim=(2, 3)))
    torch.testing.assert_close(pooled[:, channels:], cells.amax(dim=(2, 3)))
    assert (pooled[:, channels:] >= pooled[:, :channels]).all()
