"""Evaluation: per-class AP, precision/recall at the operating point, confusion, speed.

* AP: ``torchmetrics.detection.MeanAveragePrecision`` (COCO protocol, ``class_metrics=True``,
  backend ``faster_coco_eval`` when installed, else ``pycocotools``): ``ap50_95`` per class and
  ``map50_95`` from the default IoU thresholds, ``ap50`` per class from a second metric at
  IoU 0.5 only, ``map50`` from the first. AP uses every detection the model returns (its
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
* ``ms_per_image``: model forward time (batched, ``torch.inference_mode``) per image, without
  image decoding.
"""

from __future__ import annotations

import contextlib
import io
import json
import math
import time
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pandas as pd
import torch
from torch import nn
from torchvision.ops import box_iou

from ml.config import EvaluateParams
from ml.engine.data import DetectionDataset, image_records, read_image
from ml.openset.metrics import open_set_summary
from ml.progress import ProgressFn

# boxes [n, 4], labels [n], scores [n] (CPU tensors), class_names; with an objreg detector also
# feature_norm [n] (||F(x)|| of each detection's RoI), proposal_index [n] and, on an FPN backbone,
# body_features [n, C] (ml.detector.features.pool_body)
Prediction = dict[str, Any]
ImageInput = torch.Tensor | np.ndarray | str | Path

PER_CLASS_COLUMNS = ("class", "ap50", "ap50_95", "precision", "recall", "n_gt")
MISSED, BACKGROUND, UNKNOWN = "missed", "background", "unknown"


@dataclass(frozen=True)
class EvaluationReport:
    """What :func:`evaluate` returns."""

    per_class: pd.DataFrame  # class, ap50, ap50_95, precision, recall, n_gt, n_det, tp, fp, fn
    summary: dict[str, float]  # map50, map50_95, precision, recall, ms_per_image, n_images, ...
    confusion: pd.DataFrame  # index: true class (+unknown, background); columns: predicted (+missed)
    per_image: pd.DataFrame  # image, n_gt, n_det, tp, fp, fn, ms


# -- inference --------------------------------------------------------------------------------
def _as_tensor(image: ImageInput) -> torch.Tensor:
    if isinstance(image, str | Path):
        return read_image(image)
    if isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an HxWx3 RGB array, got shape {image.shape}")
        tensor = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)
        return tensor.float().div(255.0) if image.dtype == np.uint8 else tensor.float()
    if isinstance(image, torch.Tensor):
        if image.dim() != 3 or image.shape[0] != 3:
            raise ValueError(f"expected a [3, H, W] tensor, got {tuple(image.shape)}")
        return image.float().div(255.0) if image.dtype == torch.uint8 else image.float()
    raise TypeError(f"cannot use a {type(image).__name__} as an image")


def _device_of(model: nn.Module) -> torch.device:
    return next(model.parameters()).device


def _class_names(model: nn.Module) -> list[str]:
    return list(getattr(model, "classes", []))


@contextlib.contextmanager
def _predicting(model: nn.Module):
    """Eval mode, and F(x) per detection in the outputs (objreg's RoI heads), while inside; the
    model's mode and ``return_features`` are restored after."""
    heads = getattr(model, "roi_heads", None)
    has_features = hasattr(heads, "return_features")
    was_training, had_features = model.training, has_features and heads.return_features
    model.eval()
    if has_features:
        heads.return_features = True
    try:
        yield
    finally:
        if has_features:
            heads.return_features = had_features
        model.train(was_training)


@torch.inference_mode()
def _forward_timed(
    model: nn.Module, images: Sequence[torch.Tensor], device: torch.device
) -> tuple[list[dict[str, torch.Tensor]], float]:
    batch = [im.to(device) for im in images]
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    outputs = model(batch)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return outputs, time.perf_counter() - t0


def _to_prediction(output: Mapping[str, torch.Tensor], classes: Sequence[str], thr: float,
                   features: bool = False) -> Prediction:
    keep = output["scores"] >= thr
    labels = output["labels"][keep].cpu()
    prediction = {
        "boxes": output["boxes"][keep].float().cpu(),
        "labels": labels,
        "scores": output["scores"][keep].float().cpu(),
        "class_names": [classes[i - 1] if 0 < i <= len(classes) else str(i) for i in labels.tolist()],
    }
    if "features" in output:
        prediction["feature_norm"] = output["features"][keep].float().norm(dim=1).cpu()
        prediction["proposal_index"] = output["proposal_index"][keep].cpu()
        if features:
            prediction["features"] = output["features"][keep].float().cpu()
    if "body_features" in output:  # what the unknown-object rule compares (ml.openset.rejection)
        prediction["body_features"] = output["body_features"][keep].float().cpu()
    return prediction


def predict(
    model: nn.Module,
    images: Sequence[ImageInput],
    score_threshold: float = 0.0,
    *,
    batch_size: int = 4,
    device: torch.device | str | None = None,
    progress: ProgressFn | None = None,
) -> list[Prediction]:
    """Detections per image: dicts of ``boxes`` ``[n, 4]`` (x1, y1, x2, y2 pixels of the input),
    ``labels`` (1-based), ``scores`` (CPU tensors) and ``class_names``, with ``score >=
    score_threshold``.

    ``images`` are ``[3, H, W]`` tensors (float 0-1 or uint8), ``HxWx3`` RGB arrays, or paths.
    The model's train/eval mode is restored afterwards. ``progress(done, total)`` is called
    after each batch.
    """
    device = torch.device(device) if device is not None else _device_of(model)
    classes = _class_names(model)
    results: list[Prediction] = []
    with _predicting(model):
        for start in range(0, len(images), batch_size):
            chunk = [_as_tensor(im) for im in images[start : start + batch_size]]
            outputs, _ = _forward_timed(model, chunk, device)
            results.extend(_to_prediction(o, classes, score_threshold) for o in outputs)
            if progress is not None:
                progress(len(results), len(images))
    return results


def predict_dataset(
    model: nn.Module,
    dataset: DetectionDataset,
    *,
    batch_size: int = 4,
    device: torch.device | str | None = None,
    max_images: int | None = None,
    progress: ProgressFn | None = None,
    features: bool = False,
) -> tuple[list[Prediction], list[dict[str, torch.Tensor]], list[float]]:
    """``(predictions, targets, seconds_per_image)`` over ``dataset`` (no score threshold);
    ``progress(done, total)`` after each batch. ``features``: each prediction also holds F(x)
    of its detections, ``features`` ``[n, D]``."""
    device = torch.device(device) if device is not None else _device_of(model)
    classes = _class_names(model)
    n = len(dataset) if max_images is None else min(len(dataset), max_images)
    predictions: list[Prediction] = []
    targets: list[dict[str, torch.Tensor]] = []
    seconds: list[float] = []
    with _predicting(model):
        for start in range(0, n, batch_size):
            items = [dataset[i] for i in range(start, min(n, start + batch_size))]
            outputs, took = _forward_timed(model, [im for im, _ in items], device)
            predictions.extend(_to_prediction(o, classes, 0.0, features) for o in outputs)
            targets.extend(t for _, t in items)
            seconds.extend([took / len(items)] * len(items))
            if progress is not None:
                progress(len(predictions), n)
    return predictions, targets, seconds


# -- metrics ----------------------------------------------------------------------------------
def _backend(name: str) -> str:
    if name != "auto":
        return name
    try:
        import faster_coco_eval  # noqa: F401
    except ImportError:
        return "pycocotools"
    return "faster_coco_eval"


def _per_class_ap(
    preds: list[dict[str, torch.Tensor]],
    gts: list[dict[str, torch.Tensor]],
    backend: str,
    iou_thresholds: list[float] | None,
) -> tuple[dict[int, float], dict[str, float]]:
    from torchmetrics.detection import MeanAveragePrecision  # 1.5 s to import: only when scoring

    metric = MeanAveragePrecision(
        box_format="xyxy",
        iou_type="bbox",
        iou_thresholds=iou_thresholds,
        class_metrics=True,
        backend=_backend(backend),
    )
    metric.update(preds, gts)
    with contextlib.redirect_stdout(io.StringIO()):  # pycocotools prints its summary table
        result = metric.compute()
    classes = result["classes"].reshape(-1).tolist()
    per_class = result["map_per_class"].reshape(-1).tolist()
    ap = {int(c): (float(v) if v >= 0 else math.nan) for c, v in zip(classes, per_class, strict=True)}
    overall = {k: float(v) for k, v in result.items() if k.startswith("map") and v.numel() == 1}
    return ap, {k: (v if v >= 0 else math.nan) for k, v in overall.items()}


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
    ap50_95, overall = _per_class_ap(preds, gts, backend, None) if ap50_95 else ({}, {})
    ap50, overall50 = _per_class_ap(preds, gts, backend, [0.5])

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
    classes = _class_names(model)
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


# -- outputs ----------------------------------------------------------------------------------
def coco_detections(
    predictions: Sequence[Mapping[str, Any]],
    image_names: Sequence[str],
    classes: Sequence[str],
    *,
    category_ids: Mapping[str, int] | None = None,
) -> list[dict[str, Any]]:
    """COCO results entries: ``image_id`` (index), ``file_name``, ``category_id`` (the model label,
    or ``category_ids[name]``, e.g. the class registry's ids), ``category_name``, ``bbox``
    ``[x, y, w, h]`` and ``score``; ``feature_norm`` when the prediction has it. A detection
    marked in the prediction's ``unknown`` (:func:`ml.openset.rejection.label_unknowns`) is
    written as ``category_name`` ``"unknown"``, ``category_id`` 0, with ``known_as`` the class
    it scored for."""
    if len(predictions) != len(image_names):
        raise ValueError(f"{len(predictions)} predictions for {len(image_names)} image names")
    entries = []
    for image_id, (pred, name) in enumerate(zip(predictions, image_names, strict=True)):
        n = len(pred["labels"])
        norms = pred["feature_norm"].tolist() if "feature_norm" in pred else [None] * n
        unknown = pred["unknown"].tolist() if "unknown" in pred else [False] * n
        for box, label, score, norm, is_unknown in zip(
            pred["boxes"].tolist(), pred["labels"].tolist(), pred["scores"].tolist(), norms, unknown,
            strict=True,
        ):
            cls = classes[label - 1]
            x1, y1, x2, y2 = box
            entry = {
                "image_id": image_id,
                "file_name": name,
                "category_id": int(category_ids[cls]) if category_ids else int(label),
                "category_name": cls,
                "bbox": [round(x1, 2), round(y1, 2), round(x2 - x1, 2), round(y2 - y1, 2)],
                "score": round(float(score), 5),
            }
            if is_unknown:
                entry.update(category_id=0, category_name=UNKNOWN, known_as=cls)
            if norm is not None:
                entry["feature_norm"] = round(float(norm), 4)
            entries.append(entry)
    return entries


def write_coco_detections(
    predictions: Sequence[Mapping[str, Any]],
    image_names: Sequence[str],
    classes: Sequence[str],
    path: str | Path,
    *,
    category_ids: Mapping[str, int] | None = None,
) -> Path:
    """Write :func:`coco_detections` as a JSON list to ``path``."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    entries = coco_detections(predictions, image_names, classes, category_ids=category_ids)
    path.write_text(json.dumps(entries, indent=1) + "\n", encoding="utf-8")
    return path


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
    canvas = (_as_tensor(image).clamp(0, 1) * 255).round().byte().permute(1, 2, 0).numpy().copy()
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
    height = max(t.shape[0] for t in tiles)
    tiles = [np.pad(t, ((0, height - t.shape[0]), (0, 0), (0, 0))) for t in tiles]
    tiles += [np.zeros_like(tiles[0])] * (-len(tiles) % columns)
    grid = np.vstack([np.hstack(tiles[i : i + columns]) for i in range(0, len(tiles), columns)])
    out_path.parent.mkdir(parents=True, exist_ok=True)
    # JPEG quality 85: a 16-picture sheet is ~150 KB instead of ~500 KB, boxes and labels intact
    cv2.imwrite(str(out_path), cv2.cvtColor(grid, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85])
    return out_path
