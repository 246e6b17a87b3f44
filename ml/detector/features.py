"""The detector run from its body's feature maps: what a frozen body computed once is reused.

While a registration keeps the backbone body frozen (``learn.freeze``), the body's maps of an
image never change, and they are 44 % of a training step and 62 % of an inference on the
EfficientNet-Lite0 body (256 px, batch 4, this CPU). :class:`BodyFeatures` holds one image's
maps as the detector's own transform and body made them; :func:`forward_with_features` runs
the rest of the detector (FPN, RPN, RoI heads, postprocess) from them, exactly as
``GeneralizedRCNN.forward`` does from an image. ``Detector.forward`` takes such items in place
of images (mixed with images too), so the trainer, hooks and evaluation need no other path.

Formats: an image is a ``[3, H, W]`` float RGB tensor in 0-1; targets are torchvision's, boxes
in the *original* image's pixels (the forward resizes them, like the transform does).
"""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import torch
import torch.nn.functional as nnf
from torch import nn
from torchvision.models.detection.image_list import ImageList
from torchvision.models.detection.transform import resize_boxes
from torchvision.ops import roi_align


@dataclass(frozen=True)
class BodyFeatures:
    """One image's body maps (``[C, h, w]`` each, finest first, named as the FPN expects them),
    its size after the transform's resize, the padded size they were computed at, and its
    size as read (detections are mapped back to it)."""

    names: tuple[str, ...]
    maps: tuple[torch.Tensor, ...]
    image_size: tuple[int, int]
    padded_size: tuple[int, int]
    original_size: tuple[int, int]

    def to(self, device: torch.device | str, non_blocking: bool = False,
           dtype: torch.dtype = torch.float32) -> BodyFeatures:
        maps = tuple(m.to(device, dtype=dtype, non_blocking=non_blocking) for m in self.maps)
        return BodyFeatures(self.names, maps, self.image_size, self.padded_size, self.original_size)

    @property
    def nbytes(self) -> int:
        return sum(m.numel() * m.element_size() for m in self.maps)


def supports_features(model: nn.Module) -> bool:
    """Whether ``model`` has the body + FPN split this module runs from (every FPN backbone)."""
    backbone = getattr(model, "backbone", None)
    return hasattr(backbone, "body") and hasattr(backbone, "fpn")


def body_fingerprint(model: nn.Module) -> str:
    """sha256 of everything a body map depends on: the body's weights and buffers (names,
    shapes, values) and the transform's resize and normalisation. Equal fingerprints give
    equal maps for the same image."""
    digest = hashlib.sha256()
    transform = model.transform
    digest.update(repr((type(model.backbone.body).__name__, tuple(transform.min_size),
                        transform.max_size, list(transform.image_mean), list(transform.image_std),
                        transform.size_divisible)).encode())
    for name, tensor in model.backbone.body.state_dict().items():
        value = tensor.detach().cpu()
        digest.update(f"{name}:{tuple(value.shape)}:{value.dtype}".encode())
        digest.update(value.numpy().tobytes())  # logical (C) order, whatever the memory layout
    return digest.hexdigest()


def _named_maps(output) -> tuple[tuple[str, ...], tuple[torch.Tensor, ...]]:
    if isinstance(output, dict):
        return tuple(output), tuple(output.values())
    return tuple(str(i) for i in range(len(output))), tuple(output)


def compute_body_features(model: nn.Module, images: Sequence[torch.Tensor]) -> list[BodyFeatures]:
    """The body maps of each image, through the model's transform (resize, normalise, pad).

    Images of one shape are batched; each shape is its own batch, so no image is padded for
    another and its maps do not depend on what it was computed with (up to the last bits:
    oneDNN picks its kernels by batch size). Gradients flow only where the body has trainable
    parameters and grad mode is on.
    """
    out: list[BodyFeatures | None] = [None] * len(images)
    by_shape: dict[tuple[int, int], list[int]] = {}
    for i, image in enumerate(images):
        by_shape.setdefault(tuple(image.shape[-2:]), []).append(i)
    for shape, index in by_shape.items():
        image_list, _ = model.transform([images[i] for i in index])
        names, maps = _named_maps(model.backbone.body(image_list.tensors))
        padded = tuple(int(s) for s in image_list.tensors.shape[-2:])
        for j, i in enumerate(index):
            size = tuple(int(s) for s in image_list.image_sizes[j])
            out[i] = BodyFeatures(names, tuple(m[j].contiguous() for m in maps), size, padded, shape)
    return out  # type: ignore[return-value]


def _resized_targets(items: Sequence[BodyFeatures], targets: Sequence[dict]) -> list[dict]:
    resized = []
    for item, target in zip(items, targets, strict=True):
        target = dict(target)
        target["boxes"] = resize_boxes(target["boxes"], item.original_size, item.image_size)
        resized.append(target)
    return resized


def stacked_maps(items: Sequence[BodyFeatures]) -> tuple[OrderedDict[str, torch.Tensor], tuple[int, int]]:
    """Each level's maps as one batch, zero-padded at the bottom and right to the largest."""
    levels = OrderedDict()
    for level, name in enumerate(items[0].names):
        h = max(item.maps[level].shape[-2] for item in items)
        w = max(item.maps[level].shape[-1] for item in items)
        levels[name] = torch.stack([
            nnf.pad(item.maps[level], (0, w - item.maps[level].shape[-1], 0, h - item.maps[level].shape[-2]))
            for item in items])
    padded = (max(i.padded_size[0] for i in items), max(i.padded_size[1] for i in items))
    return levels, padded


def forward_with_features(model: nn.Module, items: Sequence[torch.Tensor | BodyFeatures],
                          targets: Sequence[dict] | None = None):
    """``GeneralizedRCNN.forward`` for items that are :class:`BodyFeatures` or images.

    Returns the losses dict in train mode (``targets`` required), else one detections dict
    per item in its original image's pixels.
    """
    if model.training and targets is None:
        raise ValueError("targets are needed in training mode")
    fresh = [i for i, item in enumerate(items) if not isinstance(item, BodyFeatures)]
    entries = list(items)
    if model.training:  # the transform's resize draws once per image in train mode: so does
        for _ in range(len(items) - len(fresh)):  # this, and the RPN and RoI samplers then
            model.transform.torch_choice(model.transform.min_size)  # draw as without the cache
    if fresh:
        for i, computed in zip(fresh, compute_body_features(model, [items[i] for i in fresh]), strict=True):
            entries[i] = computed
    if len({e.names for e in entries}) != 1:
        raise ValueError("the body features come from different bodies")
    levels, padded = stacked_maps(entries)
    features = model.backbone.fpn(levels)
    first = next(iter(levels.values()))
    image_list = ImageList(first.new_zeros(()).expand(len(entries), 3, *padded),
                           [e.image_size for e in entries])
    resized = _resized_targets(entries, targets) if targets is not None else None
    proposals, proposal_losses = model.rpn(image_list, features, resized)
    detections, detector_losses = model.roi_heads(features, proposals, image_list.image_sizes, resized)
    if model.training:
        return {**detector_losses, **proposal_losses}
    if getattr(model.roi_heads, "return_features", False):
        for entry, detection in zip(entries, detections, strict=True):
            detection["body_features"] = pool_body(entry, detection["boxes"])
    return model.transform.postprocess(detections, image_list.image_sizes,
                                       [e.original_size for e in entries])


#: RoIAlign of a detection on the body's coarsest map: output size, sampling ratio, aligned (the
#: edge runtime pools the same way, ``ml.edge.ops.roi_align``). Aligned: on a stride-32 map the
#: half-cell shift of ``aligned=False`` is 16 pixels; with it the rule told the unseen pears and
#: the fruit photos from the known objects less well (``benchmarks.openset_rejection``).
BODY_POOL = (7, 2, True)
#: How the 7x7 cells are reduced, concatenated in this order: the mean says what the box holds
#: on the whole, the max its strongest part. With the max beside the mean the rule lost no known
#: box on 12 models (6 ETH-80, 6 sim), where the mean alone lost some on two (docs/openset.md).
BODY_REDUCE = ("mean", "max")


def pool_body(item: BodyFeatures, boxes: torch.Tensor) -> torch.Tensor:
    """``[n, 2C]``: the body's coarsest map (``C`` channels) under each of ``boxes`` (``[n, 4]``,
    the resized image's pixels), RoI-aligned, then averaged (the first ``C``) and maxed (the
    last ``C``) over the cells (:data:`BODY_REDUCE`). What the unknown-object rule compares
    with the known classes (``ml.openset.rejection``): the ImageNet-pretrained body tells a pear
    from an apple better than the box head's F(x), which was only trained to tell the known
    apart."""
    top = item.maps[-1]
    scale = top.shape[-1] / item.padded_size[1]
    size, ratio, aligned = BODY_POOL
    pooled = roi_align(top[None].float(), [boxes.float()], size, scale, ratio, aligned=aligned)
    return torch.cat([pooled.mean(dim=(2, 3)), pooled.amax(dim=(2, 3))], dim=1)
