"""The size a new object is learned at: the cell's scenes', not the capture session's.

A capture session films one object from close by (the robot circles it), while the scenes the
model works on show several objects from the cell's working distance. Learned only from its
close-ups, the new class is the one "bigger than all the others", and the detector takes that
shortcut: in a scene it then calls every object by the new name, with a box too big. One
remedy uses the sizes measured here: zoom the new views out
(:func:`ml.engine.presets.scene_zoom_out`) by the ratio of their object size to the old
classes'. The other composes the new views into scenes among other objects
(``learn.scene_p``, :mod:`ml.engine.scenes`).
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

BORDER_PX = 4  # the frame of a view taken as the work area's colour
COLOUR_VIEWS = 8  # new views whose frames give the work area's colour


def relative_box_side(rows: pd.DataFrame) -> pd.Series:
    """Each box's geometric-mean side over its image's short side."""
    side = np.sqrt((rows["x2"] - rows["x1"]) * (rows["y2"] - rows["y1"]))
    return side / np.minimum(rows["width"], rows["height"])


def scene_zoom_range(manifest: pd.DataFrame, new_classes: Sequence[str],
                     old_classes: Sequence[str], jitter: float = 0.2,
                     min_ratio: float = 1.15) -> tuple[float, float] | None:
    """The canvas factor range (``RandomZoomOut``'s ``side_range``) that brings the new classes'
    train boxes to the size of any old class in the train split: from the largest old class's
    median size to the smallest's, ``jitter`` beyond the smallest (a capture cannot tell how big
    the object is among the others: a kiwi is a lime's size, not the median fruit's). None when
    the views are no more than ``min_ratio`` times bigger than the old classes' median (already
    at scene scale), or there is no old class to match."""
    train = manifest[(manifest["split"] == "train") & (manifest["role"] == "known")]
    new = relative_box_side(train[train["class_name"].isin(new_classes)]).median()
    old_rows = train[train["class_name"].isin(old_classes)]
    old_sides = relative_box_side(old_rows)
    old = old_sides.median()
    if not (np.isfinite(new) and np.isfinite(old)) or new < min_ratio * old:
        return None
    per_class = old_sides.groupby(old_rows["class_name"]).median()
    return max(1.0, float(new / per_class.max())), float(new / per_class.min()) * (1 + jitter)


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


def new_views_colour(manifest: pd.DataFrame, new_classes: Sequence[str], data_root: Path
                     ) -> tuple[float, float, float]:
    """:func:`work_area_colour` of the new classes' first ``COLOUR_VIEWS`` train views (their
    held-out ones when none is in the train split)."""
    rows = manifest[manifest["class_name"].isin(set(new_classes))]
    train = rows.loc[rows["split"] == "train", "image"]
    views = list(dict.fromkeys(train if len(train) else rows["image"]))
    return work_area_colour([data_root / v for v in views[:COLOUR_VIEWS]])
