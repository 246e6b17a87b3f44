"""The size a new object is learned at: the cell's scenes', not the capture session's.

A capture session films one object from close by (the robot circles it), while the scenes the
model works on show several objects from the cell's working distance. Learned only from its
close-ups, the new class is the one "bigger than all the others", and the detector takes that
shortcut: in a scene it then calls every object by the new name, with a box too big. Two
remedies use the sizes measured here: zoom the new views out
(:func:`ml.engine.presets.scene_zoom_out`) by the ratio of their object size to the old
classes', or paste crops of the new object into the other training pictures at the old
classes' size (:class:`ml.engine.presets.PasteObject`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch

from ml.engine.data import read_image

BORDER_PX = 4  # the frame of a view taken as the work area's colour


def relative_box_side(rows: pd.DataFrame) -> pd.Series:
    """Each box's geometric-mean side over its image's short side."""
    side = np.sqrt((rows["x2"] - rows["x1"]) * (rows["y2"] - rows["y1"]))
    return side / np.minimum(rows["width"], rows["height"])


def scene_zoom_range(manifest: pd.DataFrame, new_classes: Sequence[str],
                     old_classes: Sequence[str], jitter: float = 0.2,
                     min_ratio: float = 1.15) -> tuple[float, float] | None:
    """The canvas factor range (``RandomZoomOut``'s ``side_range``) that brings the new classes'
    train boxes to the old classes' median size, ``jitter`` either side; None when the views are
    no more than ``min_ratio`` times bigger (already at scene scale, or no old class to match)."""
    train = manifest[(manifest["split"] == "train") & (manifest["role"] == "known")]
    new = relative_box_side(train[train["class_name"].isin(new_classes)]).median()
    old = relative_box_side(train[train["class_name"].isin(old_classes)]).median()
    if not (np.isfinite(new) and np.isfinite(old)) or new < min_ratio * old:
        return None
    ratio = float(new / old)
    return max(1.0, ratio * (1 - jitter)), ratio * (1 + jitter)


def work_area_colour(images: Sequence[Path]) -> tuple[float, float, float]:
    """The median RGB (0-1) of the images' outer ``BORDER_PX`` frame: what the capture views
    show around the object (white paper, blue cloth)."""
    frames = []
    for path in images:
        bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if bgr is None:
            raise FileNotFoundError(f"cannot read image {path}")
        b = BORDER_PX
        frames += [bgr[:b].reshape(-1, 3), bgr[-b:].reshape(-1, 3), bgr[:, :b].reshape(-1, 3),
                   bgr[:, -b:].reshape(-1, 3)]
    if not frames:
        raise ValueError("no images to take the work area's colour from")
    blue, green, red = np.median(np.concatenate(frames), axis=0) / 255.0
    return float(red), float(green), float(blue)


def scene_size_range(manifest: pd.DataFrame, old_classes: Sequence[str],
                     quantiles: tuple[float, float] = (0.25, 0.75)) -> tuple[float, float] | None:
    """The old classes' train boxes' relative side (:func:`relative_box_side`) between
    ``quantiles``: the size the new object is pasted at; None without old boxes."""
    train = manifest[(manifest["split"] == "train") & (manifest["role"] == "known")
                     & manifest["class_name"].isin(old_classes)]
    if train.empty:
        return None
    lo, hi = relative_box_side(train).quantile(list(quantiles))
    return float(lo), float(hi)


def object_crops(manifest: pd.DataFrame, classes: Sequence[str], model_classes: Sequence[str],
                 data_root: Path, margin: float = 0.25, limit: int = 64):
    """Crops of ``classes``' train boxes with ``margin`` of their side around them (what
    :class:`ml.engine.presets.PasteObject` pastes): ``(crop [3, h, w] RGB 0-1, box in the
    crop, 1-based label in model_classes)``, at most ``limit`` spread over the views."""
    rows = manifest[(manifest["split"] == "train") & (manifest["role"] == "known")
                    & manifest["class_name"].isin(classes)]
    if len(rows) > limit:
        rows = rows.iloc[np.linspace(0, len(rows) - 1, limit).round().astype(int)]
    crops = []
    for row in rows.itertuples(index=False):
        image = read_image(data_root / row.image)
        height, width = image.shape[-2:]
        mx, my = margin * (row.x2 - row.x1), margin * (row.y2 - row.y1)
        x1, y1 = max(0, int(row.x1 - mx)), max(0, int(row.y1 - my))
        x2, y2 = min(width, int(np.ceil(row.x2 + mx))), min(height, int(np.ceil(row.y2 + my)))
        box = torch.tensor([row.x1 - x1, row.y1 - y1, row.x2 - x1, row.y2 - y1], dtype=torch.float32)
        crops.append((image[:, y1:y2, x1:x2].clone(), box, list(model_classes).index(row.class_name) + 1))
    return crops
