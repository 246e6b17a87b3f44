"""Detections scored against the ground truth: per-class AP, precision and recall at the
operating point, confusion, open-set counts.

* AP: COCO's protocol by ``faster_coco_eval`` when installed, else ``pycocotools`` (the
  evaluators torchmetrics' ``MeanAveragePrecision`` wraps, called directly with its thresholds):
  ``ap50_95`` per class and ``map50_95`` from the IoU thresholds 0.50:0.95, ``ap50`` per class
  and ``map50`` from a second pass at IoU 0.5 only. AP uses every detection the model returns (its
  ``box_score_thresh`` applies), as COCO does.
* Precision / recall at the *operating* score threshold: detections with ``score >=
  score_threshold``, greedy matching in score order to the unmatched ground truth box of the
  same class with the highest IoU >= ``iou_threshold`` (``torchvision.ops.box_iou``).
* Confusion (class-agnostic matching, same greedy rule): rows are the true class, plus
  ``unknown`` (an unmatched detection on an unknown object's box) and ``background`` (any other
  unmatched detection); columns are the predicted class, plus ``missed`` (an unmatched ground
  truth box).
* Open-set metrics in every summary (additive keys): ``a_ose``, ``wi_r80``,
  ``unknown_fp_s50/s80/s90``, ``unknown_obj_s50/s80/s90``, ``n_unknown_gt``, ``known_map50``
  (= ``map50``); definitions in :mod:`ml.openset.metrics`.
* ``ms_per_image``: the model's forward time per image (:mod:`ml.evaluation.predict`).
"""

from __future__ import annotations

import contextlib
import io
import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd
import torch
from torch import nn
from torchvision.ops import box_convert, box_iou

from ml.config import EvaluateParams
from ml.engine.data import DetectionDataset, image_records
from ml.evaluation.predict import class_names, predict_dataset
from ml.openset.metrics import open_set_summary
from ml.progress import ProgressFn

PER_CLASS_COLUMNS = ("class", "ap50", "ap50_95", "precision", "recall", "n_gt")
MISSED, BACKGROUND, UNKNOWN = "missed", "background", "unknown"


@dataclass(frozen=True)
class EvaluationReport:
    """What :func:`evaluate` returns."""

    per_class: pd.DataFrame  # class, ap50, ap50_95, precision, recall, n_gt, n_det, tp, fp, fn
    summary: dict[str, float]  # map50, map50_95, precision, recall, ms_per_image, n_images, ...
    confusion: pd.DataFrame  # index: true class (+unknown, background); columns: predicted (+missed)
    per_image: pd.DataFrame  # image, n_gt, n_det, tp, fp, fn, ms


def _backend(name: str) -> str:
    if name != "auto":
        return name
    try:
        import faster_coco_eval  # noqa: F401
    except ImportError:
        return "pycocotools"
    return "faster_coco_eval"


# The thresholds torchmetrics' MeanAveragePrecision handed COCOeval, from float32 linspaces, kept
# so that every AP stays what it was when objreg scored through torchmetrics
_IOU_THRESHOLDS = np.array(torch.linspace(0.5, 0.95, 10).tolist(), dtype=np.float64)
_RECALL_THRESHOLDS = np.array(torch.linspace(0.0, 1.0, 101).tolist(), dtype=np.float64)
_MAX_DETECTIONS = [1, 10, 100]


def _coco_tools(backend: str) -> tuple[type, type]:
    """``(COCO, COCOeval)`` of the backend; both import in milliseconds (torchmetrics, which
    wraps them, took 1.6 s of a cold registration's judge to import)."""
    if _backend(backend) == "faster_coco_eval":
        from faster_coco_eval import COCO
        from faster_coco_eval import COCOeval_faster as COCOeval
    else:
        from pycocotools.coco import COCO
        from pycocotools.cocoeval import COCOeval
    return COCO, COCOeval


def _coco_dataset(coco_class: type, items: Sequence[Mapping[str, torch.Tensor]], categories: list[int],
                  with_scores: bool):
    """``items`` (one dict of ``boxes`` xyxy and ``labels``, and ``scores`` if ``with_scores``,
    per image) as an indexed COCO object: image ids 0..n-1, annotation ids from 1, area w x h."""
    images, annotations = [], []
    for image_id, item in enumerate(items):
        images.append({"id": image_id})
        boxes = box_convert(item["boxes"], "xyxy", "xywh").tolist()
        scores = item["scores"].tolist() if with_scores else None
        for k, (box, label) in enumerate(zip(boxes, item["labels"].tolist(), strict=True)):
            annotation = {"id": len(annotations) + 1, "image_id": image_id, "bbox": box,
                          "area": box[2] * box[3], "category_id": label, "iscrowd": 0}
            if scores is not None:
                annotation["score"] = scores[k]
            annotations.append(annotation)
    coco = coco_class()
    coco.dataset = {"images": images, "annotations": annotations, "info": {"description": "objreg"},
                    "categories": [{"id": c, "name": str(c)} for c in categories]}
    with contextlib.redirect_stdout(io.StringIO()):
        coco.createIndex()
    return coco


def _per_class_ap(
    preds: list[dict[str, torch.Tensor]],
    gts: list[dict[str, torch.Tensor]],
    backend: str,
    passes: Sequence[list[float] | None],
) -> list[tuple[dict[int, float], dict[str, float]]]:
    """For each IoU-threshold list of ``passes`` (None: 0.50:0.95), ``({label: AP}, {"map":
    mean AP})`` by COCO's protocol, area all, 100 detections an image; a label without a
    ground-truth box gets NaN. The COCO datasets are built once for all passes, and each pass
    is one COCOeval for every class at once: the per-class figures are the slices of its
    precision array that evaluating each class alone gives."""
    labels = [item["labels"] for item in (*preds, *gts)]
    categories = sorted({int(c) for c in torch.cat(labels).tolist()}) if labels else []
    if not categories:
        return [({}, {"map": math.nan}) for _ in passes]
    coco, coco_eval = _coco_tools(backend)
    truth = _coco_dataset(coco, gts, categories, with_scores=False)
    detections = _coco_dataset(coco, preds, categories, with_scores=True)
    results = []
    for thresholds in passes:
        evaluation = coco_eval(truth, detections, iouType="bbox")
        evaluation.params.iouThrs = (np.array(thresholds, dtype=np.float64) if thresholds is not None
                                     else _IOU_THRESHOLDS)
        evaluation.params.recThrs = _RECALL_THRESHOLDS
        evaluation.params.maxDets = _MAX_DETECTIONS
        with contextlib.redirect_stdout(io.StringIO()):
            evaluation.evaluate()
            evaluation.accumulate()
        precision = np.asarray(evaluation.eval["precision"])[:, :, :, 0, -1]  # IoU, recall, class
        ap = {}
        for k, category in enumerate(evaluation.params.catIds):
            measured = precision[:, :, k][precision[:, :, k] > -1]
            ap[int(category)] = float(measured.mean()) if measured.size else math.nan
        measured = precision[precision > -1]
        results.append((ap, {"map": float(measured.mean()) if measured.size else math.nan}))
    return results


def _greedy_match(
    det_boxes: torch.Tensor, gt_boxes: torch.Tensor, iou_threshold: float
) -> list[int]:
    """For detections in the given (score) order, the matched gt index or -1."""
    matches = [-1] * len(det_boxes)
    if len(det_boxes) == 0 or len(gt_boxes) == 0:
        return matches
    iou = box_iou(det_boxes, gt_boxes)
    taken = torch.zeros(len(gt_boxes), dtype=torch.bool)
    for d in range(len(det_boxes)):
        row = iou[d].clone()
        row[taken] = -1.0
        best = int(torch.argmax(row))
        if row[best] >= iou_threshold:
            matches[d] = best
            taken[best] = True
    return matches


def evaluate_predictions(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    classes: Sequence[str],
    *,
    score_threshold: float = 0.5,
    iou_threshold: float = 0.5,
    backend: str = "auto",
    image_names: Sequence[str] | None = None,
    seconds_per_image: Sequence[float] | None = None,
    ap50_95: bool = True,
) -> EvaluationReport:
    """Score ``predictions`` against ``targets`` (both lists of dicts, one per image).

    Predictions hold ``boxes``, ``labels`` (1-based into ``classes``) and ``scores``; targets
    hold ``boxes`` and ``labels`` and optionally ``unknown_boxes``. ``ap50_95=False`` skips the
    COCO pass over ten IoU thresholds (AP50:95 then NaN): a registration's gate judges by AP50,
    and that pass cost it about 0.5 s a model on 168 gate images.
    """
    if len(predictions) != len(targets):
        raise ValueError(f"{len(predictions)} predictions for {len(targets)} targets")
    if not targets:
        raise ValueError("nothing to evaluate: no images")
    classes = list(classes)
    names = list(image_names) if image_names is not None else [str(i) for i in range(len(targets))]
    preds = [
        {
            "boxes": p["boxes"].detach().float().cpu().reshape(-1, 4),
            "scores": p["scores"].detach().float().cpu().reshape(-1),
            "labels": p["labels"].detach().long().cpu().reshape(-1),
        }
        for p in predictions
    ]
    gts = [
        {"boxes": t["boxes"].float().cpu().reshape(-1, 4), "labels": t["labels"].long().cpu().reshape(-1)}
        for t in targets
    ]
    scored = _per_class_ap(preds, gts, backend, [[0.5], None] if ap50_95 else [[0.5]])
    (ap50, overall50), (ap50_95, overall) = scored if ap50_95 else (scored[0], ({}, {}))

    k = len(classes)
    tp, fp, n_gt, n_det = (np.zeros(k + 1, int) for _ in range(4))
    rows = [*classes, UNKNOWN, BACKGROUND]
    cols = [*classes, MISSED]
    confusion = pd.DataFrame(0, index=pd.Index(rows, name="true"), columns=pd.Index(cols, name="predicted"))
    per_image = []
    for i, (p, t) in enumerate(zip(preds, gts, strict=True)):
        keep = p["scores"] >= score_threshold
        order = torch.argsort(p["scores"][keep], descending=True, stable=True)
        boxes, labels = p["boxes"][keep][order], p["labels"][keep][order]
        img_tp = img_fp = 0
        for c in range(1, k + 1):
            d_mask, g_mask = labels == c, t["labels"] == c
            n_gt[c] += int(g_mask.sum())
            n_det[c] += int(d_mask.sum())
            matched = _greedy_match(boxes[d_mask], t["boxes"][g_mask], iou_threshold)
            hits = sum(m >= 0 for m in matched)
            tp[c] += hits
            fp[c] += len(matched) - hits
            img_tp += hits
            img_fp += len(matched) - hits
        # class-agnostic confusion
        matched = _greedy_match(boxes, t["boxes"], iou_threshold)
        unknown = targets[i].get("unknown_boxes")
        unknown = unknown.float().cpu().reshape(-1, 4) if unknown is not None else torch.zeros(0, 4)
        for d, g in enumerate(matched):
            pred_name = classes[int(labels[d]) - 1] if 0 < int(labels[d]) <= k else str(int(labels[d]))
            if pred_name not in confusion.columns:
                confusion[pred_name] = 0
            if g >= 0:
                true_name = classes[int(t["labels"][g]) - 1]
            elif len(unknown) and float(box_iou(boxes[d : d + 1], unknown).max()) >= iou_threshold:
                true_name = UNKNOWN
            else:
                true_name = BACKGROUND
            confusion.loc[true_name, pred_name] += 1
        hit_gt = {g for g in matched if g >= 0}
        for g in range(len(t["labels"])):
            if g not in hit_gt:
                confusion.loc[classes[int(t["labels"][g]) - 1], MISSED] += 1
        n_img_gt = len(t["labels"])
        per_image.append(
            {
                "image": names[i],
                "n_gt": n_img_gt,
                "n_det": len(labels),
                "tp": img_tp,
                "fp": img_fp,
                "fn": n_img_gt - img_tp,
                "ms": 1000.0 * seconds_per_image[i] if seconds_per_image is not None else math.nan,
            }
        )

    def ratio(a: float, b: float) -> float:
        return float(a / b) if b else math.nan

    table = pd.DataFrame(
        [
            {
                "class": name,
                "ap50": ap50.get(c, math.nan),
                "ap50_95": ap50_95.get(c, math.nan),
                "precision": ratio(tp[c], tp[c] + fp[c]),
                "recall": ratio(tp[c], n_gt[c]),
                "n_gt": int(n_gt[c]),
                "n_det": int(n_det[c]),
                "tp": int(tp[c]),
                "fp": int(fp[c]),
                "fn": int(n_gt[c] - tp[c]),
            }
            for c, name in enumerate(classes, start=1)
        ],
        columns=[*PER_CLASS_COLUMNS, "n_det", "tp", "fp", "fn"],
    )
    ms = [1000.0 * s for s in seconds_per_image] if seconds_per_image is not None else []
    summary = {
        "map50": overall50.get("map", math.nan),  # the AP50 pass's mAP: COCO's map_50
        "map50_95": overall.get("map", math.nan),
        "precision": ratio(tp.sum(), tp.sum() + fp.sum()),
        "recall": ratio(tp.sum(), n_gt.sum()),
        "ms_per_image": float(np.mean(ms)) if ms else math.nan,
        "n_images": len(targets),
        "n_gt": int(n_gt.sum()),
        "unknown_detections": int(confusion.loc[UNKNOWN].sum()),
        "background_detections": int(confusion.loc[BACKGROUND].sum()),
        "score_threshold": float(score_threshold),
        "iou_threshold": float(iou_threshold),
    }
    # Open-set metrics (A-OSE, Wilderness Impact, unknown FPs by score; see ml.openset.metrics).
    unknown_targets = [{**g, "unknown_boxes": _unknown_of(t)} for g, t in zip(gts, targets, strict=True)]
    summary.update(open_set_summary(preds, unknown_targets, k, iou_threshold=iou_threshold))
    summary["known_map50"] = summary["map50"]
    return EvaluationReport(table, summary, confusion, pd.DataFrame(per_image))


def _unknown_of(target: Mapping[str, torch.Tensor]) -> torch.Tensor:
    unknown = target.get("unknown_boxes")
    return unknown.float().cpu().reshape(-1, 4) if unknown is not None else torch.zeros(0, 4)


def evaluate(
    model: nn.Module,
    manifest: pd.DataFrame,
    data_root: str | Path,
    params: EvaluateParams,
    *,
    split: str | None = "test",
    device: torch.device | str | None = None,
    max_images: int | None = None,
    progress: ProgressFn | None = None,
) -> EvaluationReport:
    """Evaluate ``model`` on the manifest's ``split`` images (all rows when ``split`` is None);
    ``progress(done, total)`` as the images are run.

    Ground truth is every known row of one of ``model.classes``; any other object (role unknown,
    or a known class the model does not have) counts as an unknown object.
    """
    frame = manifest if split is None else manifest[manifest["split"] == split]
    classes = class_names(model)
    records = image_records(frame, classes, other_known="unknown")
    dataset = DetectionDataset(records, data_root, include_unknown=True)
    predictions, targets, seconds = predict_dataset(
        model, dataset, batch_size=params.batch_size, device=device, max_images=max_images,
        progress=progress,
    )
    return evaluate_predictions(
        predictions,
        targets,
        classes,
        score_threshold=params.score_threshold,
        iou_threshold=params.iou_threshold,
        backend=params.backend,
        image_names=[r.image for r in records[: len(targets)]],
        seconds_per_image=seconds,
    )
