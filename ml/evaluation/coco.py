"""Detections in COCO's results format (``image_id``, ``category_id``, ``bbox`` as x, y, w, h,
``score``), in memory and as a JSON file.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ml.evaluation.metrics import UNKNOWN


def coco_detections(
    predictions: Sequence[Mapping[str, Any]],
    image_names: Sequence[str],
    classes: Sequence[str],
    *,
    category_ids: Mapping[str, int] | None = None,
) -> list[dict[str, Any]]:
    """COCO results entries: ``image_id`` (index), ``file_name``, ``category_id`` (the model label,
    or ``category_ids[name]``, e.g. the class registry's ids), ``category_name``, ``bbox``
    ``[x, y, w, h]`` and ``score``; ``feature_norm`` when the prediction has it. A detection
    marked in the prediction's ``unknown`` (:func:`ml.openset.rejection.label_unknowns`) is
    written as ``category_name`` ``"unknown"``, ``category_id`` 0, with ``known_as`` the class
    it scored for."""
    if len(predictions) != len(image_names):
        raise ValueError(f"{len(predictions)} predictions for {len(image_names)} image names")
    entries = []
    for image_id, (pred, name) in enumerate(zip(predictions, image_names, strict=True)):
        n = len(pred["labels"])
        norms = pred["feature_norm"].tolist() if "feature_norm" in pred else [None] * n
        unknown = pred["unknown"].tolist() if "unknown" in pred else [False] * n
        for box, label, score, norm, is_unknown in zip(
            pred["boxes"].tolist(), pred["labels"].tolist(), pred["scores"].tolist(), norms, unknown,
            strict=True,
        ):
            cls = classes[label - 1]
            x1, y1, x2, y2 = box
            entry = {
                "image_id": image_id,
                "file_name": name,
                "category_id": int(category_ids[cls]) if category_ids else int(label),
                "category_name": cls,
                "bbox": [round(x1, 2), round(y1, 2), round(x2 - x1, 2), round(y2 - y1, 2)],
                "score": round(float(score), 5),
            }
            if is_unknown:
                entry.update(category_id=0, category_name=UNKNOWN, known_as=cls)
            if norm is not None:
                entry["feature_norm"] = round(float(norm), 4)
            entries.append(entry)
    return entries


def write_coco_detections(
    predictions: Sequence[Mapping[str, Any]],
    image_names: Sequence[str],
    classes: Sequence[str],
    path: str | Path,
    *,
    category_ids: Mapping[str, int] | None = None,
) -> Path:
    """Write :func:`coco_detections` as a JSON list to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    entries = coco_detections(predictions, image_names, classes, category_ids=category_ids)
    path.write_text(json.dumps(entries, indent=1) + "\n", encoding="utf-8")
    return path
