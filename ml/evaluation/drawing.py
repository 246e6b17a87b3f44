"""Detections drawn on their pictures, one picture or a sheet of them, for people to look at.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd

from ml.evaluation.predict import ImageInput, image_tensor
from ml.grid import tile_grid

_PALETTE = [(230, 25, 75), (60, 180, 75), (0, 130, 200), (245, 130, 48), (145, 30, 180),
            (70, 240, 240), (240, 50, 230), (210, 245, 60), (0, 128, 128), (170, 110, 40)]


_UNKNOWN_COLOUR = (20, 20, 20)  # near black: no class colour of the palette


def draw_detections(
    image: ImageInput,
    prediction: Mapping[str, Any],
    classes: Sequence[str],
    score_threshold: float = 0.0,
    width: int | None = None,
) -> np.ndarray:
    """An RGB uint8 copy of ``image`` (resized to ``width`` px first, when given) with the boxes,
    class names and scores drawn on it. A detection marked in the prediction's ``unknown``
    (:func:`ml.openset.rejection.label_unknowns`) is drawn thicker in black as ``unknown``, with
    the class it scored for after a ``?``."""
    canvas = (image_tensor(image).clamp(0, 1) * 255).round().byte().permute(1, 2, 0).numpy().copy()
    scale = 1.0
    if width is not None:
        scale = width / canvas.shape[1]
        canvas = cv2.resize(canvas, (width, round(canvas.shape[0] * scale)), interpolation=cv2.INTER_AREA)
    n = len(prediction["scores"])
    unknown = prediction["unknown"].tolist() if "unknown" in prediction else [False] * n
    for box, label, score, is_unknown in zip(
        prediction["boxes"].tolist(), prediction["labels"].tolist(), prediction["scores"].tolist(),
        unknown, strict=True,
    ):
        if score < score_threshold:
            continue
        name = classes[label - 1] if 0 < label <= len(classes) else str(label)
        colour = _UNKNOWN_COLOUR if is_unknown else _PALETTE[(label - 1) % len(_PALETTE)]
        text = f"unknown ({name}?) {score:.2f}" if is_unknown else f"{name} {score:.2f}"
        x1, y1, x2, y2 = (int(round(v * scale)) for v in box)
        cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, 3 if is_unknown else 2)
        cv2.putText(canvas, text, (x1 + 2, max(12, y1 - 4)),
                    cv2.FONT_HERSHEY_SIMPLEX, 0.45, colour, 1, cv2.LINE_AA)
    return canvas


def sheet_test_images(manifest: pd.DataFrame, n_images: int) -> list[str]:
    """The first ``n_images`` known-object test images by sha256: the same ones every time."""
    test = manifest[(manifest["split"] == "test") & (manifest["role"] == "known")]
    return list(dict.fromkeys(test.sort_values("sha256")["image"]))[:n_images]


def detections_sheet(
    images: Sequence[Path],
    predictions: Sequence[Mapping[str, Any]],
    classes: Sequence[str],
    out_path: Path,
    score_threshold: float = 0.5,
    columns: int = 4,
    tile_width: int = 320,
) -> Path:
    """A grid of ``images`` with their ``predictions`` (``boxes``/``labels``/``scores``, labels
    1-based into ``classes``; ``unknown`` marks drawn as such) drawn at ``score >=
    score_threshold``, ``columns`` tiles of ``tile_width`` px wide, written to ``out_path`` (.jpg
    or .png); returns the path."""
    tiles = [draw_detections(image, prediction, classes, score_threshold, width=tile_width)
             for image, prediction in zip(images, predictions, strict=True)]
    grid = tile_grid(tiles, columns)
    out_path.parent.mkdir(parents=True, exist_ok=True)
    # JPEG quality 85: a 16-picture sheet is ~150 KB instead of ~500 KB, boxes and labels intact
    cv2.imwrite(str(out_path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
    return out_path
