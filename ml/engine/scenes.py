"""Training scenes composed from cut-outs: several objects a picture, at a scene's scale,
touching and partly hidden, on real background photographs.

The anchor is Dwibedi, Misra and Hebert, "Cut, Paste and Learn" (ICCV 2017): a detector
trained only on single objects filling plain pictures finds almost nothing in clutter, and
one trained on cut-outs pasted into real backgrounds, their edges blended, does. A cell has
what it needs: every training view shows one object on a plain work area (so a mask is one
``cv2.grabCut`` inside its box away), and background photographs (``objreg data import DIR
--role background``, the rows of role ``background``).

No well-kept library does this under a licence the product can ship: torchvision's
``SimpleCopyPaste`` lives in its references (not the package) and wants instance masks in the
target, albumentations' MIT releases only overlay stickers without updating boxes, and
AlbumentationsX's ``CopyAndPaste`` is AGPL-3.0. So the pasting is here; the masks come from
OpenCV's GrabCut, the blur of their edges from torchvision.

Formats: images are RGB float tensors ``[3, H, W]`` in 0-1, boxes XYXY pixels (x2/y2
exclusive) as float32 ``[n, 4]``, labels int64 ``[n]`` (the detector's, 1-based).
"""

from __future__ import annotations

import logging
import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as nnf
from torchvision import tv_tensors
from torchvision.transforms.v2 import functional as tvf

from ml.image_io import read_image

log = logging.getLogger(__name__)

GRABCUT_SIDE = 128  # the box region's long side while GrabCut runs (~4x faster than 256 px)
GRABCUT_ITERATIONS = 3  # mask IoU 0.981 with ETH-80's true mask (5 iterations: 0.982)
GRABCUT_MARGIN = 0.06  # the region around the box GrabCut may call background, a share of its side
MIN_MASK_SHARE = 0.1  # a mask covering less of its box than this is a failed cut-out


@dataclass(frozen=True)
class Cutout:
    """One object cut out of its picture: its pixels and mask, tight around the mask."""

    pixels: torch.Tensor  # [3, h, w] RGB 0-1
    alpha: torch.Tensor  # [h, w] float 0-1
    label: int


def grabcut_mask(image: torch.Tensor, box: Sequence[float]) -> np.ndarray | None:
    """The object's mask inside ``box`` (bool ``[H, W]`` of the whole picture), by GrabCut
    initialised with the box and run at :data:`GRABCUT_SIDE`; None when it keeps less than
    :data:`MIN_MASK_SHARE` of the box (nothing stands out from the background there)."""
    height, width = image.shape[-2:]
    x1, y1, x2, y2 = (float(v) for v in box)
    margin = GRABCUT_MARGIN * max(x2 - x1, y2 - y1)
    rx1, ry1 = max(0, math.floor(x1 - margin)), max(0, math.floor(y1 - margin))
    rx2, ry2 = min(width, math.ceil(x2 + margin)), min(height, math.ceil(y2 + margin))
    region = (image[:, ry1:ry2, rx1:rx2].permute(1, 2, 0).numpy() * 255).astype(np.uint8)
    scale = min(1.0, GRABCUT_SIDE / max(region.shape[:2]))
    small = cv2.resize(region, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA) \
        if scale < 1 else region
    sx1, sy1 = int((x1 - rx1) * scale), int((y1 - ry1) * scale)
    sx2 = min(small.shape[1], math.ceil((x2 - rx1) * scale))
    sy2 = min(small.shape[0], math.ceil((y2 - ry1) * scale))
    if sx2 - sx1 < 3 or sy2 - sy1 < 3:
        return None
    mask = np.zeros(small.shape[:2], np.uint8)
    background_model, foreground_model = np.zeros((1, 65)), np.zeros((1, 65))
    cv2.grabCut(np.ascontiguousarray(small[..., ::-1]), mask, (sx1, sy1, sx2 - sx1, sy2 - sy1),
                background_model, foreground_model, GRABCUT_ITERATIONS, cv2.GC_INIT_WITH_RECT)
    kept = np.isin(mask, (cv2.GC_FGD, cv2.GC_PR_FGD)).astype(np.uint8)
    if kept.sum() < MIN_MASK_SHARE * (sx2 - sx1) * (sy2 - sy1):
        return None
    full = np.zeros((height, width), bool)
    full[ry1:ry2, rx1:rx2] = cv2.resize(kept, (rx2 - rx1, ry2 - ry1),
                                        interpolation=cv2.INTER_NEAREST) > 0
    return full


def cut_out(image: torch.Tensor, mask: np.ndarray, label: int) -> Cutout | None:
    """``image``'s pixels under ``mask`` (bool ``[H, W]``) as a :class:`Cutout`, cropped to
    the mask; None for an empty mask."""
    ys, xs = np.nonzero(mask)
    if not len(ys):
        return None
    y1, y2, x1, x2 = ys.min(), ys.max() + 1, xs.min(), xs.max() + 1
    alpha = torch.from_numpy(mask[y1:y2, x1:x2].astype(np.float32))
    return Cutout(image[:, y1:y2, x1:x2].clone(), alpha, int(label))


def _uniform(low: float, high: float, generator: torch.Generator | None) -> float:
    return low + (high - low) * float(torch.rand((), generator=generator))


def _randint(high: int, generator: torch.Generator | None) -> int:
    """Uniform in 0..high-1."""
    return int(torch.randint(high, (), generator=generator))


def compose(background: torch.Tensor, cutouts: Sequence[Cutout], *,
            size_range: tuple[float, float] = (0.3, 0.5), min_visible: float = 0.4,
            blur_max: float = 1.5, hflip: float = 0.5,
            generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """``cutouts`` pasted into ``background`` in order (each one hides what it covers of
    the ones before): each one's longer side ``size_range`` of the picture's shorter side (a
    car seen from the side as long as a cup is tall), at a random place inside, mirrored with
    probability ``hflip``, its mask's edge blurred by a Gaussian of sigma up to ``blur_max``
    px (Dwibedi et al.'s blending: no sharp seam to learn).

    Returns ``(image, boxes, labels)``: each box is the tight box of what is left visible of
    its object; an object with less than ``min_visible`` of its pixels left visible has no
    box (a sliver of a cup is not a cup to learn).
    """
    image = background.clone()
    height, width = image.shape[-2:]
    owner = torch.full((height, width), -1, dtype=torch.int64)
    areas = []
    for index, cut in enumerate(cutouts):
        h0, w0 = cut.alpha.shape
        side = _uniform(*size_range, generator) * min(height, width)
        scale = min(side / max(h0, w0), width / w0, height / h0)
        h, w = max(2, round(h0 * scale)), max(2, round(w0 * scale))
        pixels = nnf.interpolate(cut.pixels[None], size=(h, w), mode="bilinear", antialias=True,
                                 align_corners=False)[0]
        alpha = nnf.interpolate(cut.alpha[None, None], size=(h, w), mode="bilinear",
                                align_corners=False)[0]
        if float(torch.rand((), generator=generator)) < hflip:
            pixels, alpha = pixels.flip(-1), alpha.flip(-1)
        sigma = _uniform(0.0, blur_max, generator)
        soft = tvf.gaussian_blur(alpha, [2 * math.ceil(2 * sigma) + 1] * 2, [sigma] * 2) \
            if sigma > 0.3 else alpha
        y0, x0 = _randint(height - h + 1, generator), _randint(width - w + 1, generator)
        region = image[:, y0:y0 + h, x0:x0 + w]
        image[:, y0:y0 + h, x0:x0 + w] = soft * pixels + (1 - soft) * region
        solid = alpha[0] > 0.5
        owner[y0:y0 + h, x0:x0 + w][solid] = index
        areas.append(int(solid.sum()))
    boxes, labels = [], []
    for index, cut in enumerate(cutouts):
        ys, xs = torch.nonzero(owner == index, as_tuple=True)
        if not len(ys) or len(ys) < min_visible * areas[index]:
            continue
        boxes.append([float(xs.min()), float(ys.min()), float(xs.max()) + 1, float(ys.max()) + 1])
        labels.append(cut.label)
    return (image.clamp_(0, 1), torch.tensor(boxes, dtype=torch.float32).reshape(-1, 4),
            torch.tensor(labels, dtype=torch.int64))


def scene_canvas(background: torch.Tensor, short_side: int, aspect: float = 4 / 3,
                 generator: torch.Generator | None = None) -> torch.Tensor:
    """``background`` resized to ``short_side`` on its short side, then a random crop of its
    long side to at most ``aspect`` times that (a camera picture's shape, from photos of any)."""
    height, width = background.shape[-2:]
    scale = short_side / min(height, width)
    h, w = round(height * scale), round(width * scale)
    resized = nnf.interpolate(background[None], size=(h, w), mode="bilinear", antialias=True,
                              align_corners=False)[0]
    longest = round(aspect * short_side)
    if w > longest:
        x0 = _randint(w - longest + 1, generator)
        resized = resized[:, :, x0:x0 + longest]
    elif h > longest:
        y0 = _randint(h - longest + 1, generator)
        resized = resized[:, y0:y0 + longest]
    return resized


class CutoutBank:
    """Cut-outs of up to ``per_class`` training boxes of each label (evenly spaced over the
    class's images, so both sides of a flipped capture), cut by :func:`grabcut_mask` once
    and kept.

    Args:
        boxes: ``(image path, XYXY box, label)`` of every candidate box.
        per_class: most cut-outs a label keeps.
    """

    def __init__(self, boxes: Sequence[tuple[Path, Sequence[float], int]], per_class: int) -> None:
        by_label: dict[int, list[tuple[Path, Sequence[float]]]] = {}
        for path, box, label in boxes:
            by_label.setdefault(int(label), []).append((Path(path), box))
        self.cutouts: dict[int, list[Cutout]] = {}
        failed = 0
        for label, items in sorted(by_label.items()):
            step = max(1, len(items) / per_class)
            chosen = [items[int(i * step)] for i in range(min(per_class, len(items)))]
            images: dict[Path, torch.Tensor] = {}
            for path, box in chosen:
                image = images.setdefault(path, read_image(path))
                mask = grabcut_mask(image, box)
                cut = cut_out(image, mask, label) if mask is not None else None
                if cut is None:
                    failed += 1
                    continue
                self.cutouts.setdefault(label, []).append(cut)
        if failed:
            log.info("scenes: %d of the chosen boxes gave no cut-out (nothing stood out there)", failed)

    @property
    def labels(self) -> list[int]:
        return sorted(self.cutouts)

    def __len__(self) -> int:
        return sum(len(c) for c in self.cutouts.values())

    def draw(self, label: int | None = None, generator: torch.Generator | None = None) -> Cutout | None:
        """A random cut-out of ``label`` (None: of any label, each label alike); None when the
        bank has none of it."""
        if label is None:
            if not self.cutouts:
                return None
            label = self.labels[_randint(len(self.cutouts), generator)]
        pool = self.cutouts.get(int(label))
        return pool[_randint(len(pool), generator)] if pool else None


class ComposeScene:
    """With probability ``p``, a training sample becomes a scene: a random background photo
    (:func:`scene_canvas`) with a cut-out of each class the sample shows and up to
    ``max_objects`` objects in all (the others of any class, from ``bank``), in random
    order (:func:`compose`). A group transform of the engine's dataset
    (:class:`~ml.engine.data.DetectionDataset`), called as ``(image, target)``; draws from
    torch's global RNG, which the dataset seeds per sample.
    """

    def __init__(self, bank: CutoutBank, backgrounds: Sequence[Path], p: float, max_objects: int,
                 size_range: tuple[float, float], short_side: int, min_visible: float) -> None:
        if not backgrounds:
            raise ValueError("ComposeScene needs at least one background picture")
        self.bank, self.backgrounds, self.p = bank, list(backgrounds), p
        self.max_objects, self.size_range = max_objects, size_range
        self.short_side, self.min_visible = short_side, min_visible

    def __call__(self, image: tv_tensors.Image, target: dict[str, Any]) -> tuple[Any, dict[str, Any]]:
        if float(torch.rand(())) >= self.p:
            return image, target
        own = [self.bank.draw(int(label)) for label in target["labels"]]
        own = [c for c in own if c is not None]
        if not own:
            return image, target
        extra = _randint(max(0, self.max_objects - len(own)) + 1, None)
        objects = own + [c for c in (self.bank.draw() for _ in range(extra)) if c is not None]
        order = torch.randperm(len(objects)).tolist()
        background = read_image(self.backgrounds[_randint(len(self.backgrounds), None)])
        canvas = scene_canvas(background, self.short_side)
        pixels, boxes, labels = compose(canvas, [objects[i] for i in order],
                                        size_range=self.size_range, min_visible=self.min_visible)
        return tv_tensors.Image(pixels), {
            **target, "labels": labels,
            "boxes": tv_tensors.BoundingBoxes(boxes, format="XYXY", canvas_size=tuple(pixels.shape[-2:]))}
