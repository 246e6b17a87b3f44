"""A model version's detections on the gate images, kept between registrations."""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch

from ml.dataset.fsutil import atomic_write_text


class PredictionCache:
    """A model version's detections per image (``.objreg/cache/predictions/<model>-v<N>.json``),
    so a registration runs only its candidate on the gate images the champion has already
    seen. Detections are stored unthresholded, as :func:`ml.evaluation.predict_dataset` gives
    them; labels are 1-based into that model's class list (stored beside them)."""

    def __init__(self, folder: Path, model_name: str, version: str) -> None:
        self.path = Path(folder) / f"{model_name}-v{version}.json"
        try:
            saved = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            saved = {}
        self.classes: list[str] = list(saved.get("classes", []))
        self.images: dict[str, dict[str, list]] = dict(saved.get("images", {}))

    def lookup(self, images: Sequence[str], classes: Sequence[str]) -> dict[str, dict[str, torch.Tensor]]:
        """The cached predictions of those ``images`` (when the cache's classes are ``classes``)."""
        if self.classes != list(classes):
            return {}
        return {name: _as_tensors(self.images[name]) for name in images if name in self.images}

    def store(self, classes: Sequence[str], predictions: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
        if self.classes != list(classes):
            self.classes, self.images = list(classes), {}
        for name, p in predictions.items():
            self.images[name] = {k: p[k].tolist() for k in ("boxes", "labels", "scores")}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.path, json.dumps({"classes": self.classes, "images": self.images}))


def _as_tensors(saved: Mapping[str, list]) -> dict[str, torch.Tensor]:
    return {"boxes": torch.tensor(saved["boxes"], dtype=torch.float32).reshape(-1, 4),
            "labels": torch.tensor(saved["labels"], dtype=torch.int64),
            "scores": torch.tensor(saved["scores"], dtype=torch.float32)}
