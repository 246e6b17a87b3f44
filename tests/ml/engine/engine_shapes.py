"""Tiny synthetic detection data: red discs and blue squares on white, drawn with OpenCV."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from ml.config import ModelParams, TrainParams
from ml.dataset.schema import COLUMNS

CLASSES = ["disc", "square"]
# BGR for cv2.imwrite
# "triangle": a third class (a registration's new object); "unknown": a green triangle
_COLOURS = {"disc": (40, 40, 220), "square": (220, 60, 30), "triangle": (200, 40, 200),
            "unknown": (40, 180, 40)}


def _row(image: str, cls: str, role: str, box, split: str, w: int, h: int) -> dict:
    x1, y1, x2, y2 = box if box is not None else (np.nan,) * 4
    return {
        "image": image, "sha256": "", "width": w, "height": h, "class_name": cls,
        "class_id": CLASSES.index(cls) if role == "known" and cls in CLASSES else -1, "role": role,
        "x1": x1, "y1": y1, "x2": x2, "y2": y2, "box_source": "sim", "flags": "", "split": split,
        "session": "synthetic", "added_at": "2024-01-01T00:00:00+00:00",
    }


def make_shapes(
    data_root: Path,
    *,
    per_class: int = 12,
    classes: tuple[str, ...] = tuple(CLASSES),
    splits: tuple[str, ...] = ("train",),
    size: tuple[int, int] = (128, 96),
    backgrounds: int = 2,
    unknowns: int = 0,
    pairs: int = 0,
    seed: int = 0,
) -> pd.DataFrame:
    """A manifest of ``per_class`` single-object images per class and split (PNG files), plus
    ``pairs`` images holding one object of each class side by side."""
    rng = np.random.default_rng(seed)
    w, h = size
    rows = []
    (data_root / "images").mkdir(parents=True, exist_ok=True)
    for split in splits:
        kinds = [(c, "known") for c in classes for _ in range(per_class)]
        kinds += [("", "background")] * backgrounds + [("blob", "unknown")] * unknowns
        kinds += [("pair", "known")] * pairs
        for i, (cls, role) in enumerate(kinds):
            img = np.full((h, w, 3), 255, np.uint8)
            name = f"images/{split}_{i:03d}_{cls or 'bg'}.png"
            if role == "background":
                objects = [(cls, None)]
            elif cls == "pair":
                order = list(classes) if rng.random() < 0.5 else list(classes)[::-1]
                half = w // 2
                objects = []
                for k, c in enumerate(order):
                    s = int(rng.integers(max(12, half // 2), half - 4))
                    x1 = k * half + int(rng.integers(1, half - s - 1))
                    y1 = int(rng.integers(1, h - s - 1))
                    objects.append((c, (x1, y1, x1 + s, y1 + s)))
            else:
                s = int(rng.integers(22, min(38, min(w, h) - 6)))
                x1, y1 = int(rng.integers(2, w - s - 2)), int(rng.integers(2, h - s - 2))
                objects = [(cls, (x1, y1, x1 + s, y1 + s))]
            for c, box in objects:
                if box is not None:
                    _draw(img, c if role == "known" else "unknown", box)
                rows.append(_row(name, c, role, box, split, w, h))
            cv2.imwrite(str(data_root / name), img)
    return pd.DataFrame(rows, columns=list(COLUMNS))


def _draw(img: np.ndarray, cls: str, box) -> None:
    x1, y1, x2, y2 = box
    s = x2 - x1
    colour = _COLOURS[cls]
    if cls == "square":
        cv2.rectangle(img, (x1, y1), (x2 - 1, y2 - 1), colour, -1)
    elif cls == "disc":
        cv2.circle(img, (x1 + s // 2, y1 + s // 2), s // 2, colour, -1)
    else:
        pts = np.array([[x1, y2 - 1], [x2 - 1, y2 - 1], [x1 + s // 2, y1]], np.int32)
        cv2.fillPoly(img, [pts], colour)


def tiny_model_params(**overrides) -> ModelParams:
    values = dict(
        backbone="mobilenet_v3_large_fpn", head="conv", head_channels=16, min_size=96, max_size=128,
        rpn_pre_nms_top_n_train=100, rpn_post_nms_top_n_train=30, rpn_pre_nms_top_n_test=50,
        rpn_post_nms_top_n_test=20, rpn_batch_size_per_image=64, box_batch_size_per_image=32,
        box_detections_per_img=10, anchor_sizes=[16, 32, 64],
    )
    values.update(overrides)
    values.setdefault("backbone_weights", ModelParams.weights_for(values["backbone"]))
    return ModelParams(**values)


def tiny_train_params(**overrides) -> TrainParams:
    values = dict(
        time_budget_s=30.0, batch_size=4, warmup_steps=5, num_threads=2, eval_every_s=1000.0,
        checkpoint_every_s=1000.0, val_fraction=0.0, color_jitter=0.0, scale_min=1.0,
        scale_max=1.0,
    )
    values.update(overrides)
    return TrainParams(**values)
