"""Feature-magnitude rejection: drop a detection whose ||F(x)|| is below a threshold.

The objectosphere loss pulls background and unknown RoIs to ||F|| = 0 and known ones beyond
xi, so a small magnitude says "not a known object" even when the softmax is confident. The
threshold is fitted on *training* images only: the ``quantile`` (default 5 %) of ||F|| over the
true-positive detections there (score >= ``score_threshold``, IoU >= 0.5 with a box of the
same class), i.e. the rule keeps about 95 % of the known objects it detected in training.
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
import torch
from torch import nn
from torchvision.ops import box_iou

from ml.engine.data import DetectionDataset

log = logging.getLogger(__name__)


def predict_with_features(
    model: nn.Module, dataset: DetectionDataset, *, batch_size: int = 4, max_images: int | None = None
) -> tuple[list[dict[str, torch.Tensor]], list[dict[str, torch.Tensor]]]:
    """``(predictions, targets)`` over ``dataset``; each prediction holds ``boxes`` ``[n, 4]``,
    ``labels`` ``[n]``, ``scores`` ``[n]`` and ``feature_norm`` ``[n]`` (||F(x)|| of the
    detection's RoI), all CPU tensors. The model's mode and ``return_features`` are restored."""
    heads = model.roi_heads
    was_training, had_features = model.training, heads.return_features
    device = next(model.parameters()).device
    n = len(dataset) if max_images is None else min(len(dataset), max_images)
    preds, targets = [], []
    model.eval()
    heads.return_features = True
    try:
        with torch.inference_mode():
            for start in range(0, n, batch_size):
                items = [dataset[i] for i in range(start, min(n, start + batch_size))]
                for out, (_, t) in zip(model([im.to(device) for im, _ in items]), items, strict=True):
                    preds.append({"boxes": out["boxes"].cpu(), "labels": out["labels"].cpu(),
                                  "scores": out["scores"].cpu(),
                                  "feature_norm": out["features"].norm(dim=1).cpu()})
                    targets.append(t)
    finally:
        heads.return_features = had_features
        model.train(was_training)
    return preds, targets


def fit_magnitude_threshold(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    *,
    quantile: float = 0.05,
    score_threshold: float = 0.5,
    iou_threshold: float = 0.5,
) -> float:
    """The ``quantile`` of ||F|| over true-positive detections (see module doc); 0.0 (reject
    nothing) when there are none."""
    if not 0.0 <= quantile < 1.0:
        raise ValueError(f"quantile must be in [0, 1), got {quantile}")
    norms: list[float] = []
    for p, t in zip(predictions, targets, strict=True):
        keep = p["scores"] >= score_threshold
        boxes, labels, fnorm = p["boxes"][keep], p["labels"][keep], p["feature_norm"][keep]
        gt_boxes, gt_labels = t["boxes"].float().reshape(-1, 4), t["labels"].reshape(-1)
        if len(boxes) == 0 or len(gt_boxes) == 0:
            continue
        iou = box_iou(boxes.float(), gt_boxes)
        same = labels.view(-1, 1) == gt_labels.view(1, -1)
        tp = ((iou >= iou_threshold) & same).any(dim=1)
        norms.extend(fnorm[tp].tolist())
    if not norms:
        log.warning("no true-positive detections on the training images: magnitude threshold 0")
        return 0.0
    return float(np.quantile(np.asarray(norms), quantile))


def reject_by_magnitude(
    predictions: Sequence[Mapping[str, Any]], threshold: float
) -> list[dict[str, Any]]:
    """Copies of ``predictions`` without the detections whose ``feature_norm`` < ``threshold``."""
    out = []
    for p in predictions:
        keep = p["feature_norm"] >= threshold
        out.append({k: (v[keep] if isinstance(v, torch.Tensor) else v) for k, v in p.items()})
    return out
