"""The new object's held-out views at the sizes the cell's scenes show objects, for the gate.

A capture session films the object from close by, and its held-out views show it as close. In
service the object stands among the others at the cell's working distance, as small as any of
them: the simulated kiwi is a lime's size there, half its size in its views. A new class that
learned only the close-ups can pass on its views and still be taken for a lemon at scene
scale. So the gate judges each held-out view a second time, zoomed out onto the work area's
colour by a factor spread over :func:`ml.learn.scene_scale.scene_zoom_range` (from the largest
old class's size to the smallest's). Views already at scene scale (ETH-80's) get none.

The zoomed views are files in the registration's run folder, named in a gate manifest by their
absolute path (a :class:`~ml.engine.data.DetectionDataset` joins ``data_root / image``, which
an absolute ``image`` overrides); they never enter ``data/``.
"""

from __future__ import annotations

import hashlib
from collections.abc import Sequence
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import torch
from torchvision import tv_tensors
from torchvision.transforms import v2

from ml.engine.presets import scene_zoom_out
from ml.image_io import read_image
from ml.learn.scene_scale import new_views_colour, scene_zoom_range

JPEG_QUALITY = 95
BOX = ["x1", "y1", "x2", "y2"]


def zoom_factors(n: int, side_range: tuple[float, float]) -> list[float]:
    """``n`` canvas factors spread geometrically over ``side_range`` (the middle of each of
    ``n`` equal steps), smallest first."""
    lo, hi = side_range
    return [float(lo * (hi / lo) ** ((i + 0.5) / n)) for i in range(n)]


def zoom_out(image: torch.Tensor, boxes: np.ndarray, factor: float, fill: tuple[float, float, float],
             seed: int) -> tuple[torch.Tensor, np.ndarray]:
    """``image`` (float CHW RGB, 0-1) on a canvas ``factor`` times its sides, filled with ``fill``
    (RGB 0-1), at a place drawn from ``seed``, then resized back to the image's size; the XYXY
    ``boxes`` moved with it (:func:`~ml.engine.presets.scene_zoom_out` and torchvision's ``Resize``)."""
    height, width = image.shape[-2:]
    steps = v2.Compose([scene_zoom_out((factor, factor), fill, p=1.0),
                        v2.Resize((height, width), antialias=True)])
    with torch.random.fork_rng():
        torch.manual_seed(seed)
        out, moved = steps(tv_tensors.Image(image),
                           tv_tensors.BoundingBoxes(torch.tensor(boxes, dtype=torch.float32),
                                                    format="XYXY", canvas_size=(height, width)))
    return out.as_subclass(torch.Tensor), moved.as_subclass(torch.Tensor).numpy()


def scene_scale_views(manifest: pd.DataFrame, gate: Sequence[str], new_classes: Sequence[str],
                      old_classes: Sequence[str], data_root: Path, out_dir: Path,
                      seed: int = 0) -> pd.DataFrame:
    """Manifest rows of the new classes' held-out views among the ``gate`` images zoomed out to
    scene scale, one zoomed copy a view at the factors of :func:`zoom_factors`, written under
    ``out_dir``; ``image`` is the copy's absolute path, ``sha256`` its bytes', every box of
    the view moved with it. Empty (the manifest's columns) when the views are at scene scale
    already or there is no old class."""
    side_range = scene_zoom_range(manifest, new_classes, old_classes)
    new_rows = manifest[manifest["class_name"].isin(set(new_classes))]
    held = sorted(set(new_rows.loc[new_rows["split"] == "test", "image"]) & set(gate))
    if side_range is None or not held:
        return manifest.iloc[0:0]
    fill = new_views_colour(manifest, new_classes, data_root)
    out_dir.mkdir(parents=True, exist_ok=True)
    rows = []
    for i, (image, factor) in enumerate(zip(held, zoom_factors(len(held), side_range), strict=True)):
        view = manifest[manifest["image"] == image]
        zoomed, boxes = zoom_out(read_image(data_root / image), view[BOX].to_numpy(float), factor,
                                 fill, seed + i)
        # numbered: the same stem can come from two sessions of the class (learn --update)
        path = (out_dir / f"{i:03d}-{Path(image).stem}-x{factor:.2f}.jpg").resolve()
        rgb = zoomed.mul(255).round().clamp(0, 255).to(torch.uint8).permute(1, 2, 0).numpy()
        ok, encoded = cv2.imencode(".jpg", np.ascontiguousarray(rgb[:, :, ::-1]),
                                   [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
        if not ok:
            raise OSError(f"cannot encode the zoomed view of {image}")
        path.write_bytes(encoded.tobytes())
        moved = view.copy()
        moved[BOX] = boxes
        moved["image"], moved["sha256"] = str(path), hashlib.sha256(encoded.tobytes()).hexdigest()
        rows.append(moved)
    return pd.concat(rows, ignore_index=True)
