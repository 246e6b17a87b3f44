"""The paper's open-set experiment, as library calls (the Prefect flow only orders them).

One comparison = the same data, model params, training params (budget, seed) and three (or
more) losses; for each: train (:func:`train_with_loss`), evaluate on the test split with the
open-set metrics, with and without feature-magnitude rejection, and embed the test objects'
RoI features with t-SNE (:func:`evaluate_open_set`).
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import numpy as np
import pandas as pd
import torch

from ml.config import EvaluateParams, LossParams, ModelParams, TrainParams
from ml.detector.checkpoint import load_checkpoint
from ml.detector.model import Detector
from ml.engine.data import DetectionDataset, image_records, read_image
from ml.engine.runner import TrainResult, train_detector
from ml.evaluation import EvaluationReport, detections_sheet, evaluate_predictions
from ml.openset.heads import build_open_set_detector, open_set_hooks
from ml.openset.metrics import open_set_summary
from ml.openset.rejection import (
    fit_magnitude_threshold,
    label_unknowns,
    predict_with_features,
    reject_by_magnitude,
)
from ml.openset.tsne import object_embeddings, tsne_figure
from ml.sampling import evenly_spaced
from ml.tracking import log_evaluation, log_metrics

LOSSES: tuple[str, ...] = ("standard", "objectosphere", "intraspread_objectosphere")
# Quantiles of the training true positives' ||F|| the rejection threshold is tried at
REJECTION_QUANTILES: tuple[float, ...] = (0.01, 0.02, 0.05, 0.1)
TABLE_KEYS: tuple[str, ...] = ("known_map50", "a_ose", "wi_r80", "unknown_fp_s50", "unknown_fp_s80",
                               "unknown_fp_s90", "unknown_obj_s80", "n_unknown_gt")


def train_with_loss(
    classes: Sequence[str],
    manifest: pd.DataFrame,
    data_root: str | Path,
    model: ModelParams,
    train: TrainParams,
    loss: LossParams,
    out_dir: str | Path,
    **train_kwargs: Any,
) -> tuple[Detector, TrainResult]:
    """A fresh detector for ``classes`` trained with ``loss`` (``train_detector`` under ``train``'s
    budget; ``train_kwargs`` go to it, e.g. ``mlflow_client``/``run_id``)."""
    detector = build_open_set_detector(classes, model, loss)
    hooks = [*open_set_hooks(detector), *train_kwargs.pop("hooks", ())]
    result = train_detector(detector, manifest, data_root, train, out_dir=out_dir, hooks=hooks,
                            **train_kwargs)
    return detector, result


@dataclass(frozen=True)
class OpenSetEvaluation:
    """What :func:`evaluate_open_set` returns."""

    report: EvaluationReport  # test split, every detection
    rejected: EvaluationReport  # test split, detections with ||F|| >= threshold
    threshold: float  # the magnitude threshold fitted on training images
    features: np.ndarray  # [M, D] RoI features of the test objects (t-SNE input)
    true_names: list[str]
    pred_names: list[str]
    figure: Any  # matplotlib Figure of the t-SNE
    by_set: dict[str, dict[str, float]]  # unknown set -> its open-set counts (see by_unknown_set)
    # a few test images (known, then each unknown set's) and their detections under the rule
    # (label_unknowns "report"), for a detections sheet
    sheet_images: list[Path]
    sheet_predictions: list[dict[str, Any]]
    # per quantile of REJECTION_QUANTILES: threshold, known_map50, unknown_fp_s80 after rejection
    sweep: list[dict[str, float]]


def _object_items(manifest: pd.DataFrame, data_root: Path):
    """Per test image ``(image, boxes [n, 4], names)`` of all its objects (known or unknown)."""
    rows = manifest[manifest["split"] == "test"].dropna(subset=["x1", "y1", "x2", "y2"])
    for image, group in rows.groupby("image", sort=False):
        boxes = torch.tensor(group[["x1", "y1", "x2", "y2"]].to_numpy(np.float32))
        yield read_image(data_root / str(image)), boxes, [str(n) for n in group["class_name"]]


def by_unknown_set(manifest: pd.DataFrame, image_names: Sequence[str], predictions, rejected,
                   targets, num_classes: int, iou_threshold: float = 0.5) -> dict[str, dict[str, float]]:
    """Per ``unknown_set`` of the test manifest, the open-set counts on the images showing that
    set: ``unknown_fp_s50/s80``, ``unknown_obj_s80``, ``n_unknown_gt``, and ``rej_unknown_fp_s80``
    (after magnitude rejection). Empty when the manifest has no ``unknown_set`` column."""
    if "unknown_set" not in manifest:
        return {}
    rows = manifest[(manifest["split"] == "test") & (manifest["unknown_set"].fillna("") != "")]
    out: dict[str, dict[str, float]] = {}
    for name, group in rows.groupby("unknown_set", sort=False):
        images = set(group["image"].astype(str))
        idx = [i for i, n in enumerate(image_names) if n in images]
        pick = [targets[i] for i in idx]
        plain = open_set_summary([predictions[i] for i in idx], pick, num_classes,
                                 iou_threshold=iou_threshold)
        after = open_set_summary([rejected[i] for i in idx], pick, num_classes,
                                 iou_threshold=iou_threshold)
        out[str(name)] = {"n_images": len(idx), "n_unknown_gt": plain["n_unknown_gt"],
                          "unknown_fp_s50": plain["unknown_fp_s50"],
                          "unknown_fp_s80": plain["unknown_fp_s80"],
                          "unknown_obj_s80": plain["unknown_obj_s80"],
                          "rej_unknown_fp_s80": after["unknown_fp_s80"]}
    return out


def evaluate_open_set(
    model: Detector,
    manifest: pd.DataFrame,
    data_root: str | Path,
    params: EvaluateParams,
    *,
    title: str,
    fit_max_images: int = 40,
    quantile: float = 0.05,
    seed: int = 0,
) -> OpenSetEvaluation:
    """Evaluate ``model`` on the test split (open-set metrics in both reports' summaries); fit the
    magnitude threshold on up to ``fit_max_images`` training images of known classes (spread
    evenly over the manifest, so every class is seen), at ``quantile`` and at each of
    :data:`REJECTION_QUANTILES` (the sweep)."""
    data_root = Path(data_root)
    classes = list(model.classes)
    train_rows = manifest[(manifest["split"] == "train") & (manifest["role"] == "known")]
    records = image_records(train_rows, classes)
    fit_set = DetectionDataset(evenly_spaced(records, fit_max_images), data_root)
    fit_preds, fit_targets = predict_with_features(model, fit_set, batch_size=params.batch_size)

    def fitted(q: float) -> float:
        return fit_magnitude_threshold(fit_preds, fit_targets, quantile=q,
                                       score_threshold=params.score_threshold,
                                       iou_threshold=params.iou_threshold)

    threshold = fitted(quantile)
    test_records = image_records(manifest[manifest["split"] == "test"], classes, other_known="unknown")
    test_set = DetectionDataset(test_records, data_root, include_unknown=True)
    preds, targets = predict_with_features(model, test_set, batch_size=params.batch_size)
    names = [r.image for r in test_records]

    def report(p) -> EvaluationReport:
        return evaluate_predictions(p, targets, classes, score_threshold=params.score_threshold,
                                    iou_threshold=params.iou_threshold, backend=params.backend,
                                    image_names=names)

    rejected = reject_by_magnitude(preds, threshold)
    shown = _sheet_indices(manifest, names)
    sweep = []
    for q in REJECTION_QUANTILES:
        limit = fitted(q)
        summary = report(reject_by_magnitude(preds, limit)).summary
        sweep.append({"quantile": q, "threshold": limit, "known_map50": float(summary["known_map50"]),
                      "unknown_fp_s80": float(summary["unknown_fp_s80"])})
    by_set = by_unknown_set(manifest, names, preds, rejected, targets, len(classes),
                            params.iou_threshold)
    features, true_names, pred_names, _ = object_embeddings(
        model, list(_object_items(manifest, data_root)), score_threshold=params.score_threshold)
    figure = tsne_figure(features, true_names, pred_names, title, seed=seed)
    sheet = [label_unknowns(preds[i], {"threshold": threshold}, "report") for i in shown]
    return OpenSetEvaluation(report(preds), report(rejected), threshold, features, true_names,
                             pred_names, figure, by_set, [data_root / names[i] for i in shown],
                             sheet, sweep)


def _sheet_indices(manifest: pd.DataFrame, image_names: Sequence[str], per_group: int = 4) -> list[int]:
    """Indices into ``image_names`` of the sheet's pictures: the first ``per_group`` known-object
    test images, then as many of each unknown set."""
    test = manifest[manifest["split"] == "test"]
    sets = test["unknown_set"].fillna("") if "unknown_set" in test else pd.Series("", index=test.index)
    groups = [set(test.loc[(test["role"] == "known"), "image"].astype(str))]
    groups += [set(test.loc[sets == name, "image"].astype(str)) for name in dict.fromkeys(sets) if name]
    return [i for group in groups for i in [j for j, n in enumerate(image_names) if n in group][:per_group]]


def load_model(checkpoint: str | Path) -> Detector:
    """The checkpoint's detector (its loss kind restored from the sidecar)."""
    return load_checkpoint(checkpoint)


def comparison_row(loss: str, training: Mapping[str, Any], summary: Mapping[str, float],
                   rejected: Mapping[str, float], threshold: float,
                   by_set: Mapping[str, Mapping[str, float]] | None = None,
                   sweep: Sequence[Mapping[str, float]] = ()) -> dict[str, Any]:
    """One row of the comparison table (JSON-able); ``by_set`` (unknown set -> counts) is kept
    under ``"by_set"``, the rejection ``sweep`` under ``"sweep"``."""
    row: dict[str, Any] = {"loss": loss, "steps": int(training["steps"]),
                           "epochs": float(training["epochs"])}
    row.update({k: float(summary[k]) for k in TABLE_KEYS})
    row.update({"rej_threshold": float(threshold), "rej_known_map50": float(rejected["known_map50"]),
                "rej_unknown_fp_s80": float(rejected["unknown_fp_s80"]),
                "rej_a_ose": float(rejected["a_ose"])})
    row["by_set"] = {k: dict(v) for k, v in (by_set or {}).items()}
    row["sweep"] = [dict(q) for q in sweep]
    return row


def goal_check(rows: Sequence[Mapping[str, Any]]) -> str:
    """The issue's goal, stated for the table: intraspread-objectosphere halves the unknown FPs at
    score >= 0.8 against standard, with known mAP50 within 2 points."""
    by = {r["loss"]: r for r in rows}
    if "standard" not in by or "intraspread_objectosphere" not in by:
        return "goal not checked (standard or intraspread_objectosphere missing)"
    s, i = by["standard"], by["intraspread_objectosphere"]
    if s["unknown_fp_s80"] == 0:
        return (f"goal not measurable: the standard loss makes no unknown false positive at score "
                f">= 0.8 (known mAP50 {s['known_map50']:.3f}), so there is nothing to halve")
    halved = i["unknown_fp_s80"] <= 0.5 * s["unknown_fp_s80"]
    within = abs(i["known_map50"] - s["known_map50"]) <= 0.02
    verdict = "met" if halved and within else "NOT met"
    return (f"goal {verdict}: unknown FPs at score >= 0.8 {s['unknown_fp_s80']:.0f} -> "
            f"{i['unknown_fp_s80']:.0f} ({'halved' if halved else 'not halved'}); known mAP50 "
            f"{s['known_map50']:.3f} -> {i['known_map50']:.3f} "
            f"({'within' if within else 'not within'} 2 points)")


def comparison_markdown(title: str, rows: Sequence[Mapping[str, Any]]) -> str:
    """The comparison table as markdown, with the goal check under it."""
    head = ("| loss | steps | known mAP50 | A-OSE | WI@0.8 | unk. FP >=0.5 | >=0.8 | >=0.9 | "
            "unk. objects >=0.8 | +‖F‖ rejection: thr. | mAP50 | unk. FP >=0.8 |")
    lines = [f"**{title}**", "", head, "|" + "---|" * 12]
    for r in rows:
        lines.append(
            f"| {r['loss']} | {r['steps']} | {r['known_map50']:.3f} | {r['a_ose']:.0f} | "
            f"{r['wi_r80']:.3f} | {r['unknown_fp_s50']:.0f} | {r['unknown_fp_s80']:.0f} | "
            f"{r['unknown_fp_s90']:.0f} | {r['unknown_obj_s80']:.0f}/{r['n_unknown_gt']:.0f} | "
            f"{r['rej_threshold']:.1f} | {r['rej_known_map50']:.3f} | {r['rej_unknown_fp_s80']:.0f} |")
    return "\n".join([*lines, "", goal_check(rows), "", *_by_set_lines(rows), *_sweep_lines(rows)])


def _sweep_lines(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """Known mAP50 / unknown FPs at score >= 0.8 after rejection, per threshold quantile."""
    quantiles = [q["quantile"] for q in next((r["sweep"] for r in rows if r.get("sweep")), [])]
    if not quantiles:
        return []
    lines = ["‖F‖ rejection by the threshold's quantile of the training true positives "
             "(known mAP50 / unknown FPs at score >= 0.8):", "",
             "| loss | " + " | ".join(f"q = {q:g}" for q in quantiles) + " |",
             "|" + "---|" * (len(quantiles) + 1)]
    for r in rows:
        cells = [f"{q['known_map50']:.3f} / {q['unknown_fp_s80']:.0f}" for q in r.get("sweep", [])]
        lines.append(f"| {r['loss']} | " + " | ".join(cells) + " |")
    return [*lines, ""]


def _by_set_lines(rows: Sequence[Mapping[str, Any]]) -> list[str]:
    """The unknown false positives per unknown set, one line per loss and set (none: no lines)."""
    if not any(r.get("by_set") for r in rows):
        return []
    lines = ["Unknown false positives by unknown set:", "",
             "| loss | unknown set | images | objects | unk. FP >=0.5 | >=0.8 | objects hit >=0.8 | "
             "+‖F‖ rejection: unk. FP >=0.8 |", "|" + "---|" * 8]
    for r in rows:
        for name, c in r.get("by_set", {}).items():
            lines.append(f"| {r['loss']} | {name} | {c['n_images']:.0f} | {c['n_unknown_gt']:.0f} | "
                         f"{c['unknown_fp_s50']:.0f} | {c['unknown_fp_s80']:.0f} | "
                         f"{c['unknown_obj_s80']:.0f} | {c['rej_unknown_fp_s80']:.0f} |")
    return [*lines, ""]


def log_open_set_evaluation(client, run_id: str, ev: OpenSetEvaluation, classes: list[str],
                            score_threshold: float, figure_path: Path | None = None) -> None:
    """``ev`` to the MLflow run: the metrics ``test/...`` and ``test_rejected/...``, the
    rejection threshold, the per-class and confusion tables, the t-SNE figure and a detections
    sheet; with ``figure_path`` the figure (and the sheet beside it, ``detections_*.jpg``) are
    also written there. Closes the figure."""
    log_evaluation(client, run_id, "test", ev.report.summary, ev.report.per_class, ev.report.confusion)
    log_evaluation(client, run_id, "test_rejected", ev.rejected.summary)
    log_metrics(client, run_id, {"rejection/threshold": ev.threshold})
    client.log_figure(run_id, ev.figure, "tsne.png")
    with tempfile.TemporaryDirectory() as tmp:
        sheet = detections_sheet(ev.sheet_images, ev.sheet_predictions, classes,
                                 Path(tmp) / "detections.jpg", score_threshold)
        client.log_artifact(run_id, str(sheet), artifact_path="eval")
        if figure_path is not None:
            figure_path.parent.mkdir(parents=True, exist_ok=True)
            ev.figure.savefig(figure_path, dpi=110)
            shutil.copyfile(sheet, figure_path.with_name(figure_path.stem.replace("tsne_", "detections_")
                                                         + ".jpg"))
    plt.close(ev.figure)
