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

from typing import Any

import torch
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
