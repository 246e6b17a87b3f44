"""Calibration images from a data version, and the torch-vs-edge check the export runs."""

from __future__ import annotations

from collections import Counter
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import torch

from ml.detector.model import Detector
from ml.edge import EdgeDetector, read_rgb
from ml.export.verify import match_report
from ml.sampling import evenly_spaced


def calibration_images(manifest: pd.DataFrame, data_root: str | Path, n: int,
                       split: str = "train") -> list[np.ndarray]:
    """``n`` images of ``split`` spread evenly over the manifest's sorted image list, as RGB
    ``uint8 [H, W, 3]``; only images of the most common size (the camera's) are used."""
    files = sorted(manifest.loc[manifest["split"] == split, "image"].unique())
    if not files:
        raise ValueError(f"INT8 calibration: the manifest has no '{split}' images")
    images = [read_rgb(Path(data_root) / f) for f in evenly_spaced(files, n)]
    camera = Counter(im.shape for im in images).most_common(1)[0][0]
    return [im for im in images if im.shape == camera]


def torch_detections(model: Detector, images: Sequence[np.ndarray]) -> list[tuple]:
    """The torch model's ``(boxes, labels, scores)`` numpy triples for RGB uint8 images."""
    model.eval()
    out = []
    with torch.inference_mode():
        for im in images:
            det = model([torch.from_numpy(im).permute(2, 0, 1).float().div(255.0)])[0]
            out.append((det["boxes"].numpy(), det["labels"].numpy(), det["scores"].numpy()))
    return out


def edge_matches_torch(model: Detector, bundle: str | Path, images: Sequence[np.ndarray]) -> dict:
    """:func:`ml.export.verify.match_report` of the FP32 bundle against ``model`` on ``images``."""
    edge = EdgeDetector(bundle, "fp32")
    candidate = [(d.boxes, d.labels, d.scores) for d in map(edge.detect, images)]
    return match_report(torch_detections(model, images), candidate)
