"""Candidate vs champion on the same gate images: reports, the forgetting table, the verdict."""

from __future__ import annotations

import time
from collections import Counter
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from ml.config import EvaluateParams, RegistryParams
from ml.detector.feature_cache import FeatureSource, FeatureStore
from ml.detector.features import body_fingerprint
from ml.detector.model import Detector
from ml.engine.data import DetectionDataset, ImageRecord, image_records
from ml.evaluation import EvaluationReport, evaluate_predictions, predict_dataset
from ml.gates import GateResult, forgetting_table, learn_gate, meets_bars
from ml.learn.cached_features import sha_of
from ml.learn.paired_ap import bootstrap_ap, resample_weights
from ml.learn.predictions import PredictionCache
from ml.openset.metrics import open_set_summary
from ml.openset.rejection import BODY, extend_body_rule, fit_rule, rule_facts
from ml.progress import ProgressFn


@dataclass(frozen=True)
class Judgement:
    """What :func:`judge` found."""

    candidate: EvaluationReport
    champion: EvaluationReport | None  # on the gate images without a new class (None: there were none)
    table: pd.DataFrame  # ml.gates.TABLE_COLUMNS
    gate: GateResult
    candidate_predictions: dict[str, dict[str, torch.Tensor]]  # image -> detections
    seconds: float
    champion_images_run: int  # gate images the champion had to be run on (cache misses)
    # The candidate's unknown-object rule, fitted on its true positives here (None: it found none)
    unknown_rejection: dict | None = None
    # (champion, candidate) unknown false positives at score >= 0.8 and the unknown objects, on
    # the gate images that show only unknown objects (None: there were none)
    unknown_fp: tuple[int, int, int] | None = None
    # The body-map store's hits / computed / rebuilt while judging (None: no feature cache)
    feature_cache: dict[str, int] | None = None
    # Per class, the quantiles of the judged figure (old: the drop, new: AP50) over the
    # bootstrap's draws of the gate (QUANTILES), for whoever weighs the gate afterwards
    spread: dict[str, dict[str, float]] | None = None
    # Gate images of one class on which another class fires on its box (confused_pairs rows
    # involving a new class), worst first
    confusions: tuple[dict[str, Any], ...] = ()
    # Per new class, on its held-out views: how far its score on its box stands above the best
    # other class's there (new_class_margins)
    margins: dict[str, dict[str, Any]] | None = None

    def summary(self) -> dict[str, Any]:
        """JSON-able: the per-class table, the weakest new class's AP50, old mAP50 after and
        before, the worst old drop, the verdict, the open-set figures and unknown counts."""
        new_rows = self.table[self.table["status"] == "new"]
        old_rows = self.table[self.table["status"] == "old"]
        old = len(old_rows) > 0
        return {
            "table": self.table.round(4).to_dict("records"),
            "judge_feature_cache": self.feature_cache,
            "new_ap50": float(new_rows["candidate_ap50"].min()) if len(new_rows) else None,
            "old_map50": float(old_rows["candidate_ap50"].mean()) if old else None,
            "old_map50_before": float(old_rows["champion_ap50"].mean()) if old else None,
            "worst_old_drop": float(old_rows["drop"].max()) if old else None,
            "gate": self.gate.describe(), "promoted": self.gate.passed,
            "open_set": {k: v for k, v in self.candidate.summary.items() if k != "map50"},
            "unknown_fp_s80": (dict(zip(("champion", "candidate", "objects"), self.unknown_fp, strict=True))
                               if self.unknown_fp else None),
            "unknown_rejection": rule_facts(self.unknown_rejection),
            "certainty": self.gate.certainty, "spread": self.spread,
            "confusions": list(self.confusions), "margins": self.margins,
        }


def records_for(manifest: pd.DataFrame, images: Sequence[str], classes: Sequence[str]) -> list[ImageRecord]:
    """Records of ``images`` with ``classes`` as targets; other objects count as unknown."""
    return image_records(manifest[manifest["image"].isin(set(images))], classes, other_known="unknown")


def _targets(records: Sequence[ImageRecord]) -> list[dict[str, torch.Tensor]]:
    return [{"boxes": torch.as_tensor(r.boxes), "labels": torch.as_tensor(r.labels),
             "unknown_boxes": torch.as_tensor(r.unknown_boxes)} for r in records]


def predictions_on(
    model: Detector, records: Sequence[ImageRecord], data_root: Path, batch_size: int,
    cache: PredictionCache | None = None, progress: ProgressFn | None = None,
    features: FeatureSource | None = None,
) -> tuple[dict[str, dict[str, torch.Tensor]], int]:
    """``(image -> detections, images run)``: cached ones reused, the rest predicted (from
    the body maps of ``features`` where it covers them: the same detections, without the body)."""
    known = cache.lookup([r.image for r in records], model.classes) if cache is not None else {}
    todo = [r for r in records if r.image not in known]
    if todo:
        dataset = DetectionDataset(todo, data_root, include_unknown=True, features=features)
        predictions, _, _ = predict_dataset(model, dataset, batch_size=batch_size, progress=progress)
        known.update({r.image: p for r, p in zip(todo, predictions, strict=True)})
    return known, len(todo)


def _report(model: Detector, records: Sequence[ImageRecord], predictions: dict, params: EvaluateParams,
            seconds_per_image: float) -> EvaluationReport:
    return evaluate_predictions(
        [predictions[r.image] for r in records], _targets(records), model.classes,
        score_threshold=params.score_threshold, iou_threshold=params.iou_threshold,
        backend=params.backend, image_names=[r.image for r in records],
        seconds_per_image=[seconds_per_image] * len(records), ap50_95=False,
    )


def _column(report: EvaluationReport, name: str) -> dict[str, float]:
    return dict(zip(report.per_class["class"], report.per_class[name], strict=True))


def judge(
    candidate: Detector,
    champion: Detector,
    manifest: pd.DataFrame,
    images: Sequence[str],
    data_root: Path,
    evaluate: EvaluateParams,
    gates: RegistryParams,
    new_classes: Sequence[str],
    champion_cache: PredictionCache | None = None,
    progress: ProgressFn | None = None,
    features: FeatureStore | None = None,
) -> Judgement:
    """Evaluate both models on ``images`` (the gate images) and apply the learn gates;
    ``progress(done, total)`` as the candidate (then the champion's cache misses) are run.
    ``features``: the candidate's body maps (a model with another body runs its own).

    The candidate is judged on every gate image, the champion on those without a new class:
    its old classes as they served before the new object came. An old class that fires on the
    new object's views then counts against the candidate, as it would in service. Each class's
    figure comes with its spread over ``gates.gate_resamples`` paired draws of the gate images
    (:mod:`ml.learn.paired_ap`), which the gate weighs at ``gates.gate_confidence``."""
    started = time.perf_counter()
    source = FeatureSource(features, sha_of(manifest, images)) if features is not None else None
    cand_records = records_for(manifest, images, candidate.classes)
    cand_pred, _ = predictions_on(candidate, cand_records, data_root, evaluate.batch_size,
                                  progress=progress, features=source)
    per_image = (time.perf_counter() - started) / max(len(cand_records), 1)
    new_images = set(manifest.loc[manifest["class_name"].isin(set(new_classes)), "image"])
    old_images = [i for i in images if i not in new_images]
    champ_records = records_for(manifest, old_images, champion.classes)
    same_body = source is not None and body_fingerprint(champion) == features.fingerprint
    champ_pred, ran = predictions_on(champion, champ_records, data_root, evaluate.batch_size,
                                     champion_cache, progress, source if same_body else None)
    if features is not None:
        features.trim()
    if champion_cache is not None and ran:
        champion_cache.store(champion.classes, champ_pred)
    cand_report = _report(candidate, cand_records, cand_pred, evaluate, per_image)
    champ_report = _report(champion, champ_records, champ_pred, evaluate, per_image) \
        if champ_records else None  # a gate of the new views alone: no old class to compare
    table = forgetting_table(_column(cand_report, "ap50"),
                             _column(champ_report, "ap50") if champ_report else {}, new_classes,
                             _column(cand_report, "n_gt"))
    table, spread, certainty = _with_spread(table, cand_records, cand_pred, champ_records, champ_pred,
                                            candidate.classes, champion.classes, gates,
                                            evaluate.iou_threshold)
    unknown_fp = unknown_fp_counts(cand_records, cand_pred, champ_pred, len(candidate.classes),
                                   evaluate.iou_threshold)
    rule = candidate_rule(candidate, champion, [cand_pred[r.image] for r in cand_records],
                          _targets(cand_records), f"{len(cand_records)} gate images", evaluate,
                          same_body)
    confusions = confused_pairs(cand_records, cand_pred, candidate.classes, new_classes,
                                evaluate.score_threshold, evaluate.iou_threshold)
    margins = new_class_margins(cand_records, cand_pred, candidate.classes, new_classes,
                                evaluate.iou_threshold)
    verdict = learn_gate(table, gates, unknown_fp, certainty, confusions)
    return Judgement(cand_report, champ_report, table, verdict,
                     cand_pred, time.perf_counter() - started, ran, rule, unknown_fp,
                     dict(features.stats) if features is not None else None, spread, confusions,
                     margins)


QUANTILES = (0.05, 0.1, 0.2, 0.5, 0.8, 0.9, 0.95)


def _with_spread(table: pd.DataFrame, cand_records: Sequence[ImageRecord], cand_pred: dict,
                 champ_records: Sequence[ImageRecord], champ_pred: dict, cand_classes: Sequence[str],
                 champ_classes: Sequence[str], gates: RegistryParams, iou_threshold: float):
    """``(table with ci_low / ci_high, spread, certainty)``: each class's figure (an old class's
    drop, a new class's AP50) at its one-sided bounds at ``gates.gate_confidence`` over paired
    draws of the gate images, its quantiles, and the share of draws in which the candidate
    meets every bar (None, and the table unchanged, when ``gates.gate_resamples`` is 0)."""
    if gates.gate_resamples <= 0 or not cand_records:
        return table, None, None
    weights = resample_weights(len(cand_records), gates.gate_resamples, seed=0)
    place = {r.image: i for i, r in enumerate(cand_records)}
    cand = bootstrap_ap([cand_pred[r.image] for r in cand_records], _targets(cand_records),
                        cand_classes, weights, iou_threshold=iou_threshold)
    champ = bootstrap_ap([champ_pred[r.image] for r in champ_records], _targets(champ_records),
                         champ_classes, weights, [place[r.image] for r in champ_records], iou_threshold)
    draws, low, high, spread = {}, [], [], {}
    for row in table.to_dict("records"):
        name = row["class"]
        values = cand[name] if row["status"] == "new" else champ.get(name, np.nan) - cand[name]
        draws[name] = values
        lo, hi = (np.nanquantile(values, [1 - gates.gate_confidence, gates.gate_confidence])
                  if np.isfinite(values).any() else (np.nan, np.nan))
        low.append(round(float(lo), 4))
        high.append(round(float(hi), 4))
        if np.isfinite(values).any():
            spread[name] = {f"q{round(100 * q)}": round(float(v), 4)
                            for q, v in zip(QUANTILES, np.nanquantile(values, QUANTILES), strict=True)}
    table = table.assign(ci_low=low, ci_high=high)
    passes = meets_bars(table, draws, gates)
    return table, spread, round(float(np.mean(passes)), 3)


def new_class_margins(records: Sequence[ImageRecord], predictions: dict, classes: Sequence[str],
                      new_classes: Sequence[str], iou_threshold: float) -> dict[str, dict[str, Any]]:
    """Per new class, over the gate images showing it: the margin on each of its boxes (its
    best detection's score there minus the best score another class reached on the box, 0 for
    a class that has none), their median, the share under 0.5, and the class that came closest
    most often (``nearest``): what predicts the new object being taken for that class beyond the
    captured views."""
    from torchvision.ops import box_iou

    out: dict[str, dict[str, Any]] = {}
    for name in new_classes:
        label = classes.index(name) + 1
        margins, nearest = [], Counter()
        for record in records:
            truth = record.boxes[record.labels == label]
            if not len(truth):
                continue
            p = predictions[record.image]
            on = box_iou(torch.as_tensor(truth), p["boxes"]) >= iou_threshold if len(p["boxes"]) \
                else torch.zeros(len(truth), 0, dtype=torch.bool)
            for row in on:
                best = dict.fromkeys(range(1, len(classes) + 1), 0.0)
                for c, score in zip(p["labels"][row].tolist(), p["scores"][row].tolist(), strict=True):
                    best[c] = max(best[c], score)
                own = best.pop(label)
                other = max(best, key=best.get)
                margins.append(own - best[other])
                if best[other] > 0:
                    nearest[classes[other - 1]] += 1
        if margins:
            out[name] = {"views": len(margins), "median": round(float(np.median(margins)), 3),
                         "under_0.5": round(float(np.mean(np.asarray(margins) < 0.5)), 3),
                         "nearest": nearest.most_common(1)[0][0] if nearest else None}
    return out


def confused_pairs(records: Sequence[ImageRecord], predictions: dict, classes: Sequence[str],
                   new_classes: Sequence[str], score_threshold: float,
                   iou_threshold: float) -> tuple[dict[str, Any], ...]:
    """For each class pair with a new class in it: on how many of the gate images showing
    ``shown`` a detection of ``called`` (score >= ``score_threshold``) lies on a ``shown`` box
    (IoU >= ``iou_threshold``); the pairs that happen, worst share first."""
    from torchvision.ops import box_iou

    new = set(new_classes)
    shown_in: dict[str, int] = {}
    called: dict[tuple[str, str], int] = {}
    for record in records:
        p = predictions[record.image]
        keep = p["scores"] >= score_threshold
        boxes, labels = p["boxes"][keep], p["labels"][keep]
        for name in {classes[int(label) - 1] for label in record.labels}:
            shown_in[name] = shown_in.get(name, 0) + 1
            truth = torch.as_tensor(record.boxes[record.labels == classes.index(name) + 1])
            others = {classes[int(label) - 1] for label, iou in
                      zip(labels, box_iou(boxes, truth).amax(dim=1) if len(boxes) else [], strict=True)
                      if iou >= iou_threshold and classes[int(label) - 1] != name}
            for other in others:
                if name in new or other in new:
                    called[(name, other)] = called.get((name, other), 0) + 1
    rows = [{"shown": a, "called": b, "images": shown_in[a], "count": n, "share": round(n / shown_in[a], 3)}
            for (a, b), n in called.items()]
    return tuple(sorted(rows, key=lambda r: -r["share"]))


def candidate_rule(candidate: Detector, champion: Detector, predictions: Sequence[dict],
                   targets: Sequence[dict], fitted_on: str, evaluate: EvaluateParams,
                   same_body: bool = False) -> dict | None:
    """The candidate's unknown-object rule: the champion's body rule extended by the new classes'
    means when the body is the champion's (fitted on far more images than the gate), else one
    fitted on the gate's true positives (:func:`ml.openset.rejection.fit_rule`). ``same_body``:
    already known to be the champion's (else the bodies' fingerprints are compared)."""
    champion_rule = champion.unknown_rejection
    if (champion_rule and champion_rule.get("kind") == BODY and evaluate.unknown_rule == BODY
            and (same_body or body_fingerprint(champion) == body_fingerprint(candidate))):
        return extend_body_rule(champion_rule, predictions, targets, len(candidate.classes), fitted_on,
                                score_threshold=evaluate.score_threshold,
                                iou_threshold=evaluate.iou_threshold)
    return fit_rule(predictions, targets, len(candidate.classes), fitted_on, evaluate)


def unknown_fp_counts(records: Sequence[ImageRecord], candidate: dict, champion: dict,
                      num_classes: int, iou_threshold: float) -> tuple[int, int, int] | None:
    """(champion, candidate, objects) on the images without a known object of the candidate's
    classes (the champion's own records would count the new object as unknown)."""
    only_unknown = [r for r in records if not len(r.labels) and len(r.unknown_boxes)]
    if not only_unknown:
        return None
    targets = _targets(only_unknown)
    counts = [open_set_summary([preds[r.image] for r in only_unknown], targets, num_classes,
                               iou_threshold=iou_threshold) for preds in (champion, candidate)]
    return (int(counts[0]["unknown_fp_s80"]), int(counts[1]["unknown_fp_s80"]),
            int(counts[1]["n_unknown_gt"]))
