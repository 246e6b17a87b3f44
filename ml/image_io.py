"""Reading an image file as the detector takes it (OpenCV decodes). Its own module so that the
engine's datasets and the detector's feature cache both use it without importing each other."""

from __future__ import annotations

from pathlib import Path

import cv2
import torch


def read_image(path: str | Path) -> torch.Tensor:
    """RGB float tensor ``[3, H, W]`` in 0-1 (OpenCV decodes; BGR is converted)."""
    bgr = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if bgr is None:
        raise FileNotFoundError(f"cannot read image {path}")
    rgb = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    return torch.from_numpy(rgb).permute(2, 0, 1).float().div_(255.0)
