"""Open-set detection metrics (ORE / OWOD definitions, Joseph et al. CVPR 2021).

Inputs are per-image dicts, as :func:`ml.evaluation.evaluate_predictions` takes them:
predictions ``boxes`` ``[n, 4]`` (x1, y1, x2, y2), ``labels`` ``[n]`` (1-based known class),
``scores`` ``[n]``; targets ``boxes``/``labels`` of the known objects and ``unknown_boxes``
``[u, 4]`` of the unknown objects (absent = none). "Overlaps an unknown object" means IoU >=
``iou_threshold`` (0.5) with one of the image's unknown boxes.

Definitions (all over every known class and every image):

* **A-OSE** (absolute open-set error): the number of known-class detections that overlap an
  unknown object, over *all* detections the model returns (no score threshold beyond the
  model's own ``box_score_thresh``), as ORE's ``unk_det_as_known``.
* **Wilderness Impact at recall r** (``wi_r80``, r = 0.8): per known class, detections sorted by
  score; closed-set TP/FP by VOC matching (IoU >= 0.5, each ground-truth box once, the
  highest-IoU box decides) against that class's known boxes; FP_os = detections that overlap an
  unknown object. At the rank where the class's recall is closest to r, take FP_os and TP + FP;
  WI = mean_c(FP_os) / mean_c(TP + FP) (ORE's ratio of means; classes without detections or
  without ground truth are left out; NaN when none is left). TP + FP counts every detection up
  to that rank, including those on unknown objects, as in ORE's code.
* **Unknown false positives at score >= t** (``unknown_fp_s50/s80/s90``): known-class
  detections with score >= t that overlap an unknown object (a kiwi called "apple" twice, as
  apple and lime, counts twice); ``unknown_obj_sXX`` counts the unknown *objects* hit by at
  least one such detection.
* ``n_unknown_gt``: unknown objects in the evaluated images.

Known-class mAP50 is :func:`ml.evaluation.evaluate_predictions`'s ``map50`` (ground truth
there is the known objects only); the summary repeats it as ``known_map50``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np
import torch
from torchvision.ops import box_iou

SCORE_LEVELS: tuple[float, ...] = (0.5, 0.8, 0.9)
RECALL_LEVEL = 0.8


def _unknown_boxes(target: Mapping[str, torch.Tensor]) -> torch.Tensor:
    boxes = target.get("unknown_boxes")
    return torch.zeros(0, 4) if boxes is None else boxes.float().cpu().reshape(-1, 4)


def _max_iou(boxes: torch.Tensor, others: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Per box the best IoU with ``others`` and its index (0 and -1 when there is none)."""
    if len(boxes) == 0 or len(others) == 0:
        return torch.zeros(len(boxes)), torch.full((len(boxes),), -1, dtype=torch.long)
    return box_iou(boxes, others).max(dim=1)


def unknown_hits(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    iou_threshold: float = 0.5,
) -> list[torch.Tensor]:
    """Per image, ``[n]`` the index of the unknown box each detection overlaps, -1 for none."""
    out = []
    for p, t in zip(predictions, targets, strict=True):
        iou, idx = _max_iou(p["boxes"].float().cpu().reshape(-1, 4), _unknown_boxes(t))
        out.append(torch.where(iou >= iou_threshold, idx, torch.full_like(idx, -1)))
    return out


def _class_curve(predictions, targets, hits, label: int, iou_threshold: float):
    """Cumulative (tp, fp, fp_os) arrays in score order for one class, and its gt count."""
    scores, tps, unk = [], [], []
    n_gt = 0
    for p, t, h in zip(predictions, targets, hits, strict=True):
        gt = t["boxes"].float().cpu().reshape(-1, 4)[t["labels"].cpu().reshape(-1) == label]
        n_gt += len(gt)
        mask = p["labels"].cpu().reshape(-1) == label
        boxes, s = p["boxes"].float().cpu().reshape(-1, 4)[mask], p["scores"].float().cpu().reshape(-1)[mask]
        order = torch.argsort(s, descending=True, stable=True)
        iou, idx = _max_iou(boxes[order], gt)
        taken = set()
        for d in range(len(order)):
            j = int(idx[d])
            hit = bool(iou[d] >= iou_threshold) and j not in taken
            if hit:
                taken.add(j)
            tps.append(hit)
        scores.extend(s[order].tolist())
        unk.extend((h[mask][order] >= 0).tolist())
    order = np.argsort(-np.asarray(scores), kind="stable")
    tp = np.cumsum(np.asarray(tps, float)[order]) if tps else np.zeros(0)
    fp = np.cumsum(1.0 - np.asarray(tps, float)[order]) if tps else np.zeros(0)
    fp_os = np.cumsum(np.asarray(unk, float)[order]) if unk else np.zeros(0)
    return tp, fp, fp_os, n_gt


def wilderness_impact(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    num_classes: int,
    *,
    recall_level: float = RECALL_LEVEL,
    iou_threshold: float = 0.5,
) -> float:
    """WI at ``recall_level`` (see the module docstring); NaN when no class qualifies."""
    hits = unknown_hits(predictions, targets, iou_threshold)
    fps, tpfps = [], []
    for label in range(1, num_classes + 1):
        tp, fp, fp_os, n_gt = _class_curve(predictions, targets, hits, label, iou_threshold)
        if n_gt == 0 or len(tp) == 0:
            continue
        i = int(np.argmin(np.abs(tp / n_gt - recall_level)))
        fps.append(fp_os[i])
        tpfps.append(tp[i] + fp[i])
    if not tpfps or np.mean(tpfps) == 0:
        return math.nan
    return float(np.mean(fps) / np.mean(tpfps))


def open_set_summary(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    num_classes: int,
    *,
    iou_threshold: float = 0.5,
    score_levels: Sequence[float] = SCORE_LEVELS,
    recall_level: float = RECALL_LEVEL,
) -> dict[str, float]:
    """``a_ose``, ``wi_r80``, ``unknown_fp_sXX``, ``unknown_obj_sXX`` (XX = 100 t), ``n_unknown_gt``."""
    if len(predictions) != len(targets):
        raise ValueError(f"{len(predictions)} predictions for {len(targets)} targets")
    hits = unknown_hits(predictions, targets, iou_threshold)
    summary: dict[str, float] = {
        "a_ose": int(sum(int((h >= 0).sum()) for h in hits)),
        f"wi_r{round(100 * recall_level)}": wilderness_impact(
            predictions, targets, num_classes, recall_level=recall_level, iou_threshold=iou_threshold
        ),
        "n_unknown_gt": int(sum(len(_unknown_boxes(t)) for t in targets)),
    }
    for level in score_levels:
        n_det = n_obj = 0
        for p, h in zip(predictions, hits, strict=True):
            h = h[p["scores"].float().cpu().reshape(-1) >= level]
            n_det += int((h >= 0).sum())
            n_obj += len(set(h[h >= 0].tolist()))
        summary[f"unknown_fp_s{round(100 * level)}"] = n_det
        summary[f"unknown_obj_s{round(100 * level)}"] = n_obj
    return summary
