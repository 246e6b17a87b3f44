"""Export the manifest as COCO detection JSON.

``file_name`` is the manifest's ``image`` (relative to ``data/``), so
``import_coco(path, session, images_dir=<workspace>/data)`` reads the export back. Category ids
are the registry's class ids. Only ``known`` rows become annotations; background and
unknown-object images are listed as images without annotations.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pandas as pd

from ml.dataset.classes import ClassRegistry
from ml.dataset.fsutil import atomic_write_text
from ml.dataset.manifest import images_of, rows_for_split


def to_coco(df: pd.DataFrame, classes: ClassRegistry, split: str | None = None) -> dict[str, Any]:
    if split is not None:
        df = rows_for_split(df, split)
    images = images_of(df)
    image_ids = {name: i for i, name in enumerate(images["image"], start=1)}
    known = df[(df["role"] == "known") & df["x1"].notna()]
    used = set(known["class_id"].astype(int))
    active = set(classes.active().values())
    categories = [{"id": e.id, "name": e.name, "supercategory": "object"}
                  for e in sorted(classes.entries, key=lambda e: e.id)
                  if e.id in active or e.id in used]
    annotations = []
    for ann_id, row in enumerate(known.itertuples(index=False), start=1):
        w, h = float(row.x2 - row.x1), float(row.y2 - row.y1)
        annotations.append({"id": ann_id, "image_id": image_ids[row.image],
                            "category_id": int(row.class_id),
                            "bbox": [float(row.x1), float(row.y1), w, h], "area": w * h,
                            "iscrowd": 0})
    return {
        "info": {"description": "objreg dataset export"},
        "images": [{"id": image_ids[r.image], "file_name": r.image, "width": int(r.width),
                    "height": int(r.height)} for r in images.itertuples(index=False)],
        "annotations": annotations,
        "categories": categories,
    }


def export_coco(df: pd.DataFrame, classes: ClassRegistry, path: Path,
                split: str | None = None) -> dict[str, Any]:
    """Write :func:`to_coco` to ``path`` atomically and return it."""
    coco = to_coco(df, classes, split)
    atomic_write_text(Path(path), json.dumps(coco, indent=1) + "\n")
    return coco
