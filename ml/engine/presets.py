"""Augmentation presets (torchvision ``transforms.v2``; every geometric step moves the boxes).

Training, in order, each part switched by :class:`~ml.config.TrainParams`:

* horizontal / vertical flip (``hflip``, ``vflip`` probabilities);
* ``rot90``: a random multiple of 90 degrees, as keras-frcnn's ``rot_90`` that the paper trained
  with (boxes stay exact; a 576x432 picture becomes 432x576, the detector resizes either);
* ``RandomAffine``: free rotation up to ``rotation_deg`` (loose boxes, off by default) and zoom
  ``scale_min``..``scale_max`` (the detector resizes every image to ``min_size``, so only a zoom
  of the content is a real scale jitter); uncovered corners are filled white like the paper;
* colour jitter of brightness, contrast and saturation by ``color_jitter`` (no hue: hue is
  what tells a lime from a lemon);
* boxes clamped to the image, and boxes left smaller than 2 px removed with their labels.

Evaluation uses no transform.

:func:`scene_zoom_out` is for a registration's new views, applied before the above: a capture
session films the object closer than the cell's scenes show objects, and a class only ever
seen bigger than the others is learned as "the big one" (it then fires on every object in a
scene). Zooming the views out to the scenes' object size removes that shortcut.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any

import torch
import torch.nn.functional as nnf
from torchvision import tv_tensors
from torchvision.transforms import v2

from ml.config import TrainParams

_MIN_BOX_SIDE = 2.0
_WHITE = 1.0


def _rot90_boxes(boxes: torch.Tensor, height: int, width: int, k: int) -> tuple[torch.Tensor, int, int]:
    """XYXY boxes under ``torch.rot90(image, k, dims=(-2, -1))`` (counter-clockwise)."""
    for _ in range(k % 4):
        x1, y1, x2, y2 = boxes.unbind(-1)
        boxes = torch.stack([y1, width - x2, y2, width - x1], dim=-1)
        height, width = width, height
    return boxes, height, width


class RandomRot90(v2.Transform):
    """Rotate by ``k * 90`` degrees, k uniform in 0..3; boxes exact, canvas swapped for odd k."""

    def make_params(self, flat_inputs: list[Any]) -> dict[str, Any]:
        return {"k": int(torch.randint(0, 4, ()).item())}

    def transform(self, inpt: Any, params: dict[str, Any]) -> Any:
        k = params["k"]
        if k == 0:
            return inpt
        if isinstance(inpt, tv_tensors.BoundingBoxes):
            if inpt.format != tv_tensors.BoundingBoxFormat.XYXY:
                raise ValueError("RandomRot90 expects XYXY boxes")
            height, width = inpt.canvas_size
            boxes, h, w = _rot90_boxes(inpt.as_subclass(torch.Tensor), height, width, k)
            return tv_tensors.wrap(boxes, like=inpt, canvas_size=(h, w))
        if isinstance(inpt, tv_tensors.Image | tv_tensors.Mask):
            return tv_tensors.wrap(torch.rot90(inpt.as_subclass(torch.Tensor), k, dims=(-2, -1)), like=inpt)
        return inpt  # labels and other plain tensors


def scene_zoom_out(side_range: tuple[float, float], fill: tuple[float, float, float],
                   p: float) -> v2.RandomZoomOut:
    """With probability ``p``, the picture on a canvas ``side_range`` times its sides, filled
    with ``fill`` (RGB 0-1: the work area's colour), at a random place: the object shrinks
    by that factor once the detector resizes the canvas."""
    return v2.RandomZoomOut(fill={tv_tensors.Image: list(fill), "others": 0},
                            side_range=side_range, p=p)


class PasteObject:
    """Paste one object crop into the picture, at a random free place and a given size.

    For a registration's replayed scenes: the new object then appears among the old ones, at
    their size, and the detector must tell it apart by its looks (a class seen only in
    close-ups is otherwise learned as "the big object"). torchvision's ``SimpleCopyPaste``
    lives in its references, not the library, and needs instance masks; a box crop with a
    feathered edge is enough on a plain work area.

    Args:
        crops: (crop ``[3, h, w]`` RGB 0-1, the object's XYXY box in it ``[4]``, label).
        size_range: the pasted box's geometric-mean side over the picture's short side.
        p: probability of pasting (else the sample passes unchanged).
        max_cover: a place is free when the crop covers at most this share of every box.
        feather: the blend ramp's width, as a share of the crop's shorter side.
        tries: places tried before giving up on this sample.
    Called as ``(image, target)`` with a ``tv_tensors.Image`` and ``boxes`` / ``labels``.
    """

    def __init__(self, crops: Sequence[tuple[torch.Tensor, torch.Tensor, int]],
                 size_range: tuple[float, float], p: float, max_cover: float = 0.0,
                 feather: float = 0.2, tries: int = 10) -> None:
        if not crops:
            raise ValueError("PasteObject needs at least one crop")
        self.crops, self.size_range, self.p = list(crops), size_range, p
        self.max_cover, self.feather, self.tries = max_cover, feather, tries

    def __call__(self, image: tv_tensors.Image, target: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
        if float(torch.rand(())) >= self.p:
            return image, target
        crop, box, label = self.crops[int(torch.randint(len(self.crops), ()))]
        height, width = image.shape[-2:]
        lo, hi = self.size_range
        side = (lo + (hi - lo) * float(torch.rand(()))) * min(height, width)
        scale = side / math.sqrt(float((box[2] - box[0]) * (box[3] - box[1])))
        scale = min(scale, height / crop.shape[-2], width / crop.shape[-1])
        h, w = max(2, round(crop.shape[-2] * scale)), max(2, round(crop.shape[-1] * scale))
        boxes = target["boxes"].as_subclass(torch.Tensor)
        for _ in range(self.tries):
            y0 = int(torch.randint(height - h + 1, ()))
            x0 = int(torch.randint(width - w + 1, ()))
            if _covers(boxes, (x0, y0, x0 + w, y0 + h)) <= self.max_cover:
                break
        else:
            return image, target
        resized = nnf.interpolate(crop[None], size=(h, w), mode="bilinear", antialias=True,
                                  align_corners=False)[0]
        alpha = _feathered(h, w, self.feather)
        pixels = image.as_subclass(torch.Tensor).clone()
        region = pixels[:, y0:y0 + h, x0:x0 + w]
        pixels[:, y0:y0 + h, x0:x0 + w] = alpha * resized + (1 - alpha) * region
        pasted = box * torch.tensor([w / crop.shape[-1], h / crop.shape[-2]] * 2) + torch.tensor(
            [x0, y0, x0, y0], dtype=torch.float32)
        target = {**target,
                  "boxes": tv_tensors.wrap(torch.cat([boxes, pasted[None].to(boxes.dtype)]),
                                           like=target["boxes"]),
                  "labels": torch.cat([target["labels"], torch.tensor([label])])}
        return tv_tensors.wrap(pixels, like=image), target


def _covers(boxes: torch.Tensor, rect: tuple[int, int, int, int]) -> float:
    """The largest share of any of ``boxes`` that ``rect`` covers (0 without boxes)."""
    if not len(boxes):
        return 0.0
    x1, y1, x2, y2 = rect
    iw = (boxes[:, 2].clamp(max=x2) - boxes[:, 0].clamp(min=x1)).clamp(min=0)
    ih = (boxes[:, 3].clamp(max=y2) - boxes[:, 1].clamp(min=y1)).clamp(min=0)
    area = ((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])).clamp(min=1e-6)
    return float((iw * ih / area).max())


def _feathered(h: int, w: int, feather: float) -> torch.Tensor:
    """``[1, h, w]`` alpha: 1 inside, ramping to 0 over the outer ``feather`` of the short side."""
    ramp = max(1.0, feather * min(h, w))
    ys = torch.arange(h, dtype=torch.float32)
    xs = torch.arange(w, dtype=torch.float32)
    dy = torch.minimum(ys + 0.5, h - ys - 0.5)[:, None]
    dx = torch.minimum(xs + 0.5, w - xs - 0.5)[None, :]
    return (torch.minimum(dy, dx) / ramp).clamp(max=1.0)[None]


def train_transforms(params: TrainParams) -> v2.Compose:
    """The training augmentation for ``params`` (see the module docstring)."""
    steps: list[v2.Transform] = []
    if params.hflip > 0:
        steps.append(v2.RandomHorizontalFlip(p=params.hflip))
    if params.vflip > 0:
        steps.append(v2.RandomVerticalFlip(p=params.vflip))
    if params.rot90:
        steps.append(RandomRot90())
    if params.rotation_deg > 0 or (params.scale_min, params.scale_max) != (1.0, 1.0):
        steps.append(
            v2.RandomAffine(
                degrees=params.rotation_deg,
                scale=(params.scale_min, params.scale_max),
                fill=_WHITE,
            )
        )
    if params.color_jitter > 0:
        cj = params.color_jitter
        steps.append(v2.ColorJitter(brightness=cj, contrast=cj, saturation=cj))
    steps.append(v2.ClampBoundingBoxes())
    steps.append(v2.SanitizeBoundingBoxes(min_size=_MIN_BOX_SIDE))
    return v2.Compose(steps)
