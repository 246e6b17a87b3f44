"""Feature-magnitude rejection: drop a detection whose ||F(x)|| is below a threshold.

The objectosphere loss pulls background and unknown RoIs to ||F|| = 0 and known ones beyond
xi, so a small magnitude says "not a known object" even when the softmax is confident. The
threshold is fitted on *training* images only: the ``quantile`` (default 5 %) of ||F|| over the
true-positive detections there (score >= ``score_threshold``, IoU >= 0.5 with a box of the
same class), i.e. the rule keeps about 95 % of the known objects it detected in training.

In service the fitted rule (:func:`rejection_rule`) is kept with the model: the base-training
flow fits it on training images (:func:`fit_unknown_rejection`), the learn flow on the gate
images its judge has already run the candidate on (no extra forward pass in the minute).
``objreg detect`` then reports a detection below the threshold as ``unknown``
(:func:`label_unknowns`).
"""

from __future__ import annotations

import logging
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from torch import nn
from torchvision.ops import box_iou, nms

from ml.config import EvaluateParams
from ml.engine.data import DetectionDataset, image_records
from ml.sampling import evenly_spaced

log = logging.getLogger(__name__)


def predict_with_features(
    model: nn.Module, dataset: DetectionDataset, *, batch_size: int = 4, max_images: int | None = None
) -> tuple[list[dict[str, torch.Tensor]], list[dict[str, torch.Tensor]]]:
    """``(predictions, targets)`` over ``dataset``; each prediction holds ``boxes`` ``[n, 4]``,
    ``labels`` ``[n]``, ``scores`` ``[n]`` and ``feature_norm`` ``[n]`` (||F(x)|| of the
    detection's RoI), all CPU tensors (:func:`ml.evaluation.predict_dataset`)."""
    from ml.evaluation import predict_dataset  # ml.evaluation imports ml.openset.metrics

    predictions, targets, _ = predict_dataset(model, dataset, batch_size=batch_size,
                                              max_images=max_images)
    return predictions, targets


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
    norms = true_positive_norms(predictions, targets, score_threshold=score_threshold,
                                iou_threshold=iou_threshold)
    if not norms:
        log.warning("no true-positive detections on the training images: magnitude threshold 0")
        return 0.0
    return float(np.quantile(np.asarray(norms), quantile))


def true_positive_norms(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    *,
    score_threshold: float = 0.5,
    iou_threshold: float = 0.5,
) -> list[float]:
    """||F|| of the detections with score >= ``score_threshold`` that overlap a box of their own
    class with IoU >= ``iou_threshold``."""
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
    return norms


def _select(prediction: Mapping[str, Any], keep: torch.Tensor) -> dict[str, Any]:
    """``prediction`` with only the detections where ``keep`` (tensors and per-detection lists)."""
    n = len(keep)
    out: dict[str, Any] = {}
    for key, value in prediction.items():
        if isinstance(value, torch.Tensor) and value.shape[:1] == (n,):
            out[key] = value[keep]
        elif isinstance(value, list) and len(value) == n:
            out[key] = [v for v, k in zip(value, keep.tolist(), strict=True) if k]
        else:
            out[key] = value
    return out


def reject_by_magnitude(
    predictions: Sequence[Mapping[str, Any]], threshold: float
) -> list[dict[str, Any]]:
    """Copies of ``predictions`` without the detections whose ``feature_norm`` < ``threshold``."""
    return [_select(p, p["feature_norm"] >= threshold) for p in predictions]


# -- in service: a fitted rule kept with the model, applied by ``objreg detect`` ----------------
UNKNOWN_MODES = ("report", "drop", "off")


def rejection_rule(threshold: float, quantile: float, true_positives: int, fitted_on: str) -> dict[str, Any]:
    """The JSON a model keeps (checkpoint sidecar ``unknown_rejection``, export manifest): a
    detection with ||F(x)|| below ``threshold`` is not one of the known classes."""
    return {"threshold": float(threshold), "quantile": float(quantile),
            "true_positives": int(true_positives), "fitted_on": fitted_on}


def fit_rejection_rule(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    fitted_on: str,
    *,
    quantile: float = 0.05,
    score_threshold: float = 0.5,
    iou_threshold: float = 0.5,
) -> dict[str, Any] | None:
    """:func:`rejection_rule` from the true positives among ``predictions`` (which carry
    ``feature_norm``); None when there are none (no rule rather than a threshold of 0)."""
    norms = true_positive_norms(predictions, targets, score_threshold=score_threshold,
                                iou_threshold=iou_threshold)
    if not norms:
        return None
    return rejection_rule(float(np.quantile(np.asarray(norms), quantile)), quantile, len(norms),
                          fitted_on)


def fit_unknown_rejection(
    model: nn.Module,
    manifest: pd.DataFrame,
    data_root: str | Path,
    params: EvaluateParams,
    *,
    split: str = "train",
    max_images: int = 40,
) -> dict[str, Any] | None:
    """Fit the rule (at ``params.unknown_quantile``) on up to ``max_images`` images of ``split``
    holding known objects (spread evenly over the manifest, so every class is seen); None when
    the model finds none of them."""
    classes = list(model.classes)
    rows = manifest[(manifest["split"] == split) & (manifest["role"] == "known")]
    records = image_records(rows, classes)
    if not records:
        return None
    dataset = DetectionDataset(evenly_spaced(records, max_images), data_root)
    predictions, targets = predict_with_features(model, dataset, batch_size=params.batch_size)
    return fit_rejection_rule(predictions, targets, f"{len(dataset)} {split} images",
                              quantile=params.unknown_quantile, score_threshold=params.score_threshold,
                              iou_threshold=params.iou_threshold)


def label_unknowns(prediction: Mapping[str, Any], threshold: float | None, mode: str,
                   *, iou_threshold: float = 0.5) -> dict[str, Any]:
    """One image's detections under the rule: ``off`` (or no threshold) leaves them; ``drop``
    removes those with ``feature_norm < threshold``; ``report`` keeps them, marked in
    ``unknown`` ``[n]`` bool, after a class-agnostic NMS among them (``torchvision.ops.nms`` at
    ``iou_threshold``): the class detections one unknown object gave are reported once, as
    their highest-scoring one."""
    if mode not in UNKNOWN_MODES:
        raise ValueError(f"unknown mode {mode!r}: one of {', '.join(UNKNOWN_MODES)}")
    n = len(prediction["scores"])
    if mode == "off" or threshold is None or "feature_norm" not in prediction:
        return {**prediction, "unknown": torch.zeros(n, dtype=torch.bool)}
    below = prediction["feature_norm"] < threshold
    if mode == "drop":
        return {**_select(prediction, ~below), "unknown": torch.zeros(int((~below).sum()), dtype=torch.bool)}
    weak = torch.nonzero(below).flatten()
    kept = weak[nms(prediction["boxes"][weak].float(), prediction["scores"][weak].float(), iou_threshold)]
    keep = ~below
    keep[kept] = True
    return {**_select(prediction, keep), "unknown": below[keep]}


def report_unknowns(prediction: Mapping[str, Any], rule: Mapping[str, Any] | None) -> dict[str, Any]:
    """:func:`label_unknowns` in ``report`` mode with a model's fitted ``rule`` (its
    ``unknown_rejection``; None: nothing is marked), as the detections sheets draw them."""
    return label_unknowns(prediction, rule["threshold"] if rule else None, "report")


def predict_reporting_unknowns(model, paths: Sequence[Path], score_threshold: float) -> list[dict[str, Any]]:
    """``model``'s detections on ``paths`` at ``score_threshold``, those below its fitted unknown
    rule (``model.unknown_rejection``) reported as category ``unknown`` (:func:`report_unknowns`)."""
    from ml.evaluation import predict

    return [report_unknowns(p, model.unknown_rejection) for p in predict(model, paths, score_threshold)]
