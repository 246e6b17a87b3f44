"""Replay memory against forgetting: which old images train again beside a new object.

The paper retrains on the new object's images *plus all old data*. That costs nothing extra per
step but dilutes each epoch; a bounded memory of ``k`` images per old class (iCaRL's herding on
the classes' RoI features, Rebuffi et al. 2017) keeps the most representative views instead.

The memory lives in one JSON file (``.objreg/replay-memory.json``): class -> image paths, plus
the model version whose features chose them. A class is chosen once, with the champion of the
day, and chosen again only when its images leave the manifest, so a registration pays for the
classes it has never memorised (after base training: none, the base flow fills the memory).
"""

from __future__ import annotations

import json
import random
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ml.dataset.fsutil import atomic_write_text
from ml.detector.features import BodyFeatures
from ml.engine.data import ImageRecord
from ml.learn.imprint import chunk_box_features

ProgressFn = Callable[[int, int], None]


@torch.no_grad()
def box_features(
    model: nn.Module,
    records: Sequence[ImageRecord],
    data_root: str | Path,
    batch_size: int = 4,
    progress: ProgressFn | None = None,
    maps: Callable[[ImageRecord], BodyFeatures] | None = None,
) -> np.ndarray:
    """F(x) of each record's own-class boxes, averaged: ``[len(records), D]`` float32.

    F(x) is the box head's output (the predictor's input) on the RoIAligned *ground-truth* box,
    i.e. what the classifier sees of that object. A record's class is its ``group``; boxes of
    other classes in the same scene are left out. ``maps``: a record's body maps (a frozen
    body's, :class:`ml.detector.feature_cache.FeatureStore`), so that only the FPN and the box
    head run on it (:func:`ml.learn.imprint.chunk_box_features`).
    """
    was_training = model.training
    model.eval()
    rows: list[np.ndarray] = []
    try:
        for start in range(0, len(records), batch_size):
            batch = records[start:start + batch_size]
            features = chunk_box_features(model, batch, Path(data_root), maps)
            for record, part in zip(batch, features.split([len(r.labels) for r in batch]), strict=True):
                own = torch.as_tensor(record.labels == record.labels[0], device=part.device)
                rows.append(part[own].mean(0).cpu().numpy())  # the group is the first box's class
            if progress is not None:
                progress(min(start + batch_size, len(records)), len(records))
    finally:
        model.train(was_training)
    dim = rows[0].shape[0] if rows else 0
    return np.stack(rows).astype(np.float32) if rows else np.zeros((0, dim), np.float32)


def herding(features: np.ndarray, k: int) -> list[int]:
    """iCaRL herding: ``k`` row indices whose running mean tracks the class mean best.

    Rows are L2-normalised first (as iCaRL does). Greedy: at step t pick the unused row that
    brings the mean of the picked rows closest to the class mean. Returns all rows (in herding
    order) when ``k >= n``.
    """
    n = len(features)
    if n == 0 or k <= 0:
        return []
    unit = features / np.maximum(np.linalg.norm(features, axis=1, keepdims=True), 1e-12)
    mean = unit.mean(0)
    chosen: list[int] = []
    total = np.zeros_like(mean)
    available = np.ones(n, dtype=bool)
    for t in range(1, min(k, n) + 1):
        gaps = np.linalg.norm(mean - (total + unit) / t, axis=1)
        gaps[~available] = np.inf
        best = int(np.argmin(gaps))
        chosen.append(best)
        available[best] = False
        total += unit[best]
    return chosen


def random_choice(n: int, k: int, seed: int) -> list[int]:
    """``min(k, n)`` distinct indices, seeded (the baseline herding is measured against)."""
    return sorted(random.Random(seed).sample(range(n), min(k, n)))


def by_class(records: Sequence[ImageRecord], classes: Sequence[str]) -> dict[str, list[ImageRecord]]:
    """The records of each class in ``classes`` (by their group), in record order."""
    groups: dict[str, list[ImageRecord]] = {c: [] for c in classes}
    for record in records:
        if record.group in groups:
            groups[record.group].append(record)
    return groups


class ReplayMemory:
    """class -> chosen image paths (data-relative), with how they were chosen."""

    def __init__(self, entries: Mapping[str, Mapping[str, Any]] | None = None) -> None:
        self.entries: dict[str, dict[str, Any]] = {k: dict(v) for k, v in (entries or {}).items()}

    @classmethod
    def load(cls, path: Path) -> ReplayMemory:
        """The memory at ``path``; empty when the file is missing or unreadable (it is a cache)."""
        try:
            return cls(json.loads(Path(path).read_text(encoding="utf-8")).get("classes", {}))
        except (OSError, ValueError, AttributeError):
            return cls()

    def save(self, path: Path) -> None:
        Path(path).parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(Path(path), json.dumps({"classes": self.entries}, indent=1, sort_keys=True))

    def images(self, name: str) -> list[str]:
        return list(self.entries.get(name, {}).get("images", []))

    def missing(self, groups: Mapping[str, Sequence[ImageRecord]], per_class: int,
                selection: str) -> list[str]:
        """Classes whose entry is absent, chosen another way or with fewer images than asked
        (while more exist), or names an image no longer among the class's records."""
        stale = []
        for name, records in groups.items():
            entry = self.entries.get(name)
            present = {r.image for r in records}
            if (entry is None or entry.get("selection") != selection
                    or len(entry["images"]) < min(per_class, len(records))
                    or not set(entry["images"]) <= present):
                stale.append(name)
        return stale

    def choose(
        self,
        name: str,
        records: Sequence[ImageRecord],
        per_class: int,
        selection: str,
        *,
        model: nn.Module | None = None,
        data_root: str | Path | None = None,
        model_version: str = "",
        seed: int = 0,
        progress: ProgressFn | None = None,
        maps: Callable[[ImageRecord], BodyFeatures] | None = None,
    ) -> list[str]:
        """Choose ``per_class`` images of class ``name`` (``herding`` needs model + data_root;
        ``maps``: the records' cached body maps, as :func:`box_features` takes them)."""
        if selection == "herding":
            if model is None or data_root is None:
                raise ValueError("herding needs the model and the data root")
            features = box_features(model, records, data_root, progress=progress, maps=maps)
            picked = herding(features, per_class)
        elif selection == "random":
            picked = random_choice(len(records), per_class, seed)
        else:
            raise ValueError(f"unknown replay selection {selection!r} (herding, random)")
        images = [records[i].image for i in picked]
        self.entries[name] = {"images": images, "selection": selection,
                              "model_version": model_version, "candidates": len(records)}
        return images
