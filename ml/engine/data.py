"""The manifest as a torch ``Dataset`` of (image, target) pairs, its sampler and collate fn.

Which rows become what, for a detector whose known classes are ``classes``:

* ``role == "known"`` and ``class_name in classes``: a target box, label
  ``classes.index(class_name) + 1`` (0 is the background).
* ``role == "unknown"`` / ``"background"``: no target box; the image is trained as background
  (an unknown object's box is kept aside as ``unknown_boxes`` for evaluation).
* ``role == "known"`` of a class *not* in ``classes``: training would teach a real object as
  background, so by default (``other_known="drop"``) such images are left out; with
  ``other_known="unknown"`` (what evaluation uses) the object counts as an unknown one.

Images are read with OpenCV and returned as RGB float tensors ``[3, H, W]`` in 0-1.
"""

from __future__ import annotations

import logging
import math
from collections.abc import Callable, Iterator, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import numpy as np
import pandas as pd
import torch
from torch.utils.data import Dataset, Sampler
from torchvision import tv_tensors

from ml.dataset.schema import BOX_COLUMNS
from ml.detector.feature_cache import FeatureSource
from ml.detector.features import BodyFeatures
from ml.image_io import read_image  # its callers may import it from here too

log = logging.getLogger(__name__)

REQUIRED_COLUMNS: tuple[str, ...] = ("image", "class_name", "role", *BOX_COLUMNS, "split")
Target = dict[str, torch.Tensor]


class ManifestError(ValueError):
    """The manifest lacks columns or holds rows the engine cannot use."""


@dataclass(frozen=True)
class ImageRecord:
    """One image and its boxes, as the engine sees it."""

    image: str  # path relative to data/
    boxes: np.ndarray  # [n, 4] float32 x1, y1, x2, y2 pixels
    labels: np.ndarray  # [n] int64, 1-based
    unknown_boxes: np.ndarray = field(default_factory=lambda: np.zeros((0, 4), np.float32))
    group: str = "background"  # first target class, "unknown" or "background" (for splitting)


def _check_columns(manifest: pd.DataFrame) -> None:
    missing = [c for c in REQUIRED_COLUMNS if c not in manifest.columns]
    if missing:
        raise ManifestError(f"manifest lacks column(s): {', '.join(missing)}")


def _box(row) -> list[float] | None:
    """The row's box as floats, or None when absent (NaN) or degenerate."""
    try:
        box = [float(getattr(row, c)) for c in BOX_COLUMNS]
    except (TypeError, ValueError):
        return None
    if not all(math.isfinite(v) for v in box) or box[2] <= box[0] or box[3] <= box[1]:
        return None
    return box


def image_records(
    manifest: pd.DataFrame,
    classes: Sequence[str],
    *,
    other_known: Literal["drop", "unknown"] = "drop",
) -> list[ImageRecord]:
    """Group the manifest's rows (one per box) into one :class:`ImageRecord` per image.

    Rows with a known class but no box or a degenerate box (x2 <= x1 or y2 <= y1) are skipped
    with a warning. Records come in the manifest's order of first appearance.
    """
    _check_columns(manifest)
    label_of = {name: i + 1 for i, name in enumerate(classes)}
    records: list[ImageRecord] = []
    skipped_boxes = dropped_images = 0
    # one pass over the rows (a groupby with a pass per image took 0.5 s for 200 images)
    by_image: dict[str, tuple[list, list, list, list[bool]]] = {}
    for row in manifest[["image", "role", "class_name", *BOX_COLUMNS]].itertuples(index=False):
        boxes, labels, unknown, drop = by_image.setdefault(row.image, ([], [], [], [False]))
        box = _box(row)
        if row.role == "known" and row.class_name in label_of:
            if box is None:
                skipped_boxes += 1
                continue
            boxes.append(box)
            labels.append(label_of[row.class_name])
        elif row.role == "known" and other_known == "drop":
            drop[0] = True
        elif row.role in ("known", "unknown"):
            if box is not None:
                unknown.append(box)
        elif row.role != "background":
            raise ManifestError(f"{row.image}: unknown role '{row.role}'")
    for image, (boxes, labels, unknown, drop) in by_image.items():
        if drop[0]:
            dropped_images += 1
            continue
        if labels:
            group = next(c for c in classes if label_of[c] == labels[0])
        else:
            group = "unknown" if unknown else "background"
        records.append(
            ImageRecord(
                image=str(image),
                boxes=np.asarray(boxes, np.float32).reshape(-1, 4),
                labels=np.asarray(labels, np.int64),
                unknown_boxes=np.asarray(unknown, np.float32).reshape(-1, 4),
                group=group,
            )
        )
    if skipped_boxes:
        log.warning("skipped %d known-class row(s) without a usable box", skipped_boxes)
    if dropped_images:
        log.info("left out %d image(s) showing a known class outside %s", dropped_images, classes)
    return records


def holdout_split(
    records: Sequence[ImageRecord], fraction: float, seed: int
) -> tuple[list[ImageRecord], list[ImageRecord]]:
    """``(train, held_out)``: about ``fraction`` of each group's images held out (at least one
    from every group with two or more images, so a new class is always watched)."""
    if fraction <= 0:
        return list(records), []
    by_group: dict[str, list[int]] = {}
    for i, r in enumerate(records):
        by_group.setdefault(r.group, []).append(i)
    generator = torch.Generator().manual_seed(seed)
    held: set[int] = set()
    for group in sorted(by_group):
        idx = by_group[group]
        if len(idx) < 2:
            continue
        n = min(len(idx) - 1, max(1, round(fraction * len(idx))))
        order = torch.randperm(len(idx), generator=generator)[:n].tolist()
        held.update(idx[j] for j in order)
    train = [r for i, r in enumerate(records) if i not in held]
    return train, [r for i, r in enumerate(records) if i in held]


def _sample_seed(seed: int, epoch: int, index: int) -> int:
    return (seed * 1_000_003 + epoch * 7_919 + index * 104_729 + 12_345) % (2**63 - 1)


class DetectionDataset(Dataset):
    """(image ``[3, H, W]`` float RGB, target) for each :class:`ImageRecord`.

    The target holds ``boxes`` (float32 ``[n, 4]``), ``labels`` (int64 ``[n]``), ``image_id``
    (the record index) and, with ``include_unknown``, ``unknown_boxes``.

    Augmentation is deterministic: sample ``i`` of epoch ``e`` is transformed under a torch RNG
    seeded from ``(seed, e, i)``, whatever the worker count, and without touching the global
    RNG (so a resumed run sees the same augmentations). ``group_transforms`` (record group ->
    transform) runs before ``transform`` on that group's records only. The images ``features``
    covers come as their frozen body's cached maps (:class:`BodyFeatures`, mirrored by its
    ``hflip``) instead of pixels, with neither transform.
    """

    def __init__(
        self,
        records: Sequence[ImageRecord],
        data_root: str | Path,
        transform: Callable | None = None,
        *,
        seed: int = 0,
        include_unknown: bool = False,
        group_transforms: Mapping[str, Callable] | None = None,
        features: FeatureSource | None = None,
    ) -> None:
        self.records = list(records)
        self.features = features
        self.data_root = Path(data_root)
        self.transform = transform
        self.group_transforms = dict(group_transforms or {})
        self.seed = seed
        self.include_unknown = include_unknown
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.records)

    def image_path(self, index: int) -> Path:
        return self.data_root / self.records[index].image

    def __getitem__(self, index: int) -> tuple[torch.Tensor | BodyFeatures, Target]:
        record = self.records[index]
        if (self.features is not None and self.features.covers(record.image)
                and record.group not in self.group_transforms):  # those need the pixels
            return self._cached_item(index)
        image = read_image(self.image_path(index))
        boxes = torch.from_numpy(record.boxes.copy())
        labels = torch.from_numpy(record.labels.copy())
        transforms = [t for t in (self.group_transforms.get(record.group), self.transform) if t]
        if transforms:
            canvas = tuple(image.shape[-2:])
            target = {
                "boxes": tv_tensors.BoundingBoxes(boxes, format="XYXY", canvas_size=canvas),
                "labels": labels,
            }
            with torch.random.fork_rng(devices=[]):
                torch.manual_seed(_sample_seed(self.seed, self.epoch, index))
                image = tv_tensors.Image(image)
                for transform in transforms:
                    image, target = transform(image, target)
            image = image.as_subclass(torch.Tensor).contiguous()
            boxes = target["boxes"].as_subclass(torch.Tensor).float()
            labels = target["labels"]
        return image, self._target(index, boxes, labels)

    def _target(self, index: int, boxes: torch.Tensor, labels: torch.Tensor) -> Target:
        out: Target = {
            "boxes": boxes.reshape(-1, 4).float(),
            "labels": labels.to(torch.int64),
            "image_id": torch.tensor(index, dtype=torch.int64),
        }
        if self.include_unknown:
            out["unknown_boxes"] = torch.from_numpy(self.records[index].unknown_boxes.copy())
        return out

    def _cached_item(self, index: int) -> tuple[BodyFeatures, Target]:
        """The record's body maps from ``features`` (mirrored with probability ``hflip``, under
        the sample's seed), with its boxes mirrored alike; no other augmentation."""
        record, source = self.records[index], self.features
        generator = torch.Generator().manual_seed(_sample_seed(self.seed, self.epoch, index))
        mirrored = source.hflip > 0 and float(torch.rand((), generator=generator)) < source.hflip
        entry = source.store.get(source.sha_of[record.image], self.image_path(index), mirrored)
        boxes = torch.from_numpy(record.boxes.copy())
        if mirrored:
            width = entry.original_size[1]
            boxes = torch.stack([width - boxes[:, 2], boxes[:, 1], width - boxes[:, 0], boxes[:, 3]], dim=1)
        return entry, self._target(index, boxes, torch.from_numpy(record.labels.copy()))


def collate(batch: Sequence[tuple[torch.Tensor, Target]]) -> tuple[list[torch.Tensor], list[Target]]:
    """Images of different sizes stay a list (torchvision's detection ``collate_fn``)."""
    images, targets = zip(*batch, strict=True)
    return list(images), list(targets)


class EpochSampler(Sampler[int]):
    """A seeded shuffle per epoch that can start mid-epoch (for exact resume).

    Epoch ``e``'s order is ``randperm(n)`` under a generator seeded from ``(seed, e)``: a pure
    function of the epoch, so no sampler state needs saving.
    """

    def __init__(self, size: int, seed: int, shuffle: bool = True) -> None:
        self.size = size
        self.seed = seed
        self.shuffle = shuffle
        self.epoch = 0
        self.start = 0

    def set_epoch(self, epoch: int, start: int = 0) -> None:
        self.epoch = epoch
        self.start = start

    def order(self, epoch: int) -> list[int]:
        if not self.shuffle:
            return list(range(self.size))
        generator = torch.Generator().manual_seed(self.seed * 65_537 + epoch)
        return torch.randperm(self.size, generator=generator).tolist()

    def __iter__(self) -> Iterator[int]:
        return iter(self.order(self.epoch)[self.start :])

    def __len__(self) -> int:
        return max(0, self.size - self.start)
