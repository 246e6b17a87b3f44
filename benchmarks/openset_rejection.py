"""Which rule tells an unknown object from a known one, on a standard-loss model that detects.

    python -m benchmarks.openset_rejection [--data eth80,sim] [--seeds 0,1] [--max-steps 250]

The open-set issue's service goal: with the rule on, at most 0.10 known-class detections at
score >= 0.8 per image of an unknown object, while known-class recall (score >= 0.5, IoU 0.5)
falls by no more than 2 points. Each data source is the open-set experiment's
(``ml.openset.data``: ETH-80 apple/cup/car with cow as background and pear unseen; the sim's
apple/tomato/lime with kiwi and ficus unseen; both with the fruit-detection photos of kinds
the model never saw). One standard-loss model per data source and seed is trained (cached in
``benchmarks/results/cache/openset/``), then every rule is scored on the same detections:

* ``norm of F``: ||F(x)|| below a threshold (``evaluate.unknown_rule: norm``, the paper's);
* ``mahalanobis of F``: the squared Mahalanobis distance of F(x) to its predicted class's mean,
  one covariance shared by the classes (Ledoit-Wolf; Lee et al. 2018's score);
* ``mahalanobis of body``: the same on the body's coarsest map under the box
  (``ml.detector.features.pool_body``): ``evaluate.unknown_rule: body_mahalanobis`` with
  ``unknown_per_class_threshold: false`` (the default until 2026-12-20);
* ``per-class mahalanobis`` of the body (not shipped): each class its own covariance, pure
  (alpha 0) or half the shared one (alpha 0.5);
* ``class-scaled mahalanobis`` of the body: that distance over its class's median held-out
  distance, a threshold per class (the default since 2026-12-20). "body" is the RoIAlign cells
  averaged and maxed (the default since 2026-12-20), "body mean" the averaged half alone.

The Mahalanobis rules are ``ml.openset.rejection``'s own code. Each rule is fitted on the
true-positive detections of the training images (known classes, score >= 0.5); its threshold
is the ``1 - q`` quantile (``--quantiles``; 0: the largest) of the *held-out* scores: each true
positive scored by a rule fitted without its fold (four contiguous folds per class, i.e. the
ETH-80 instances). The norm has nothing to fit, so its held-out scores are its training ones.
The table also gives each rule's best operating point on the test itself (the lowest threshold
that keeps the recall drop within 2 points): how separable the two are at all, not a figure a
fitted rule can claim. Prints tables; writes ``benchmarks/results/openset_rejection.json`` and,
per data source and seed, a detections sheet (``openset_rejection_<data>_seed<S>.jpg``: known
test objects, then each unknown set, with the shipped rule; unknowns in black) at score >= 0.8.
"""

from __future__ import annotations

import argparse
import os
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from torchvision.ops import box_iou

from benchmarks.common import ETH80, RESULTS, SHARED_DATA, write_result
from ml.config import LossParams, ModelParams, SimParams, TrainParams
from ml.detector.checkpoint import load_checkpoint
from ml.engine.data import DetectionDataset, image_records
from ml.evaluation import detections_sheet, predict_dataset
from ml.openset.data import ETH80_KNOWN, SIM_KNOWN, open_set_data
from ml.openset.experiment import train_with_loss
from ml.openset.rejection import (
    BodyRule,
    class_scales,
    contiguous_folds,
    fit_body_rule,
    held_out_distances,
    label_unknowns,
    own_class_matches,
)

CACHE = RESULTS / "cache" / "openset"
KNOWN_SCORE, UNKNOWN_SCORE, MAX_RECALL_DROP = 0.5, 0.8, 0.02


# ---------------------------------------------------------------------------- the rules
class NormRule:
    """||F(x)||: small means unknown (the score is its negative). Nothing to fit."""

    name = "norm"

    def fit(self, features: np.ndarray, labels: np.ndarray, num_classes: int) -> NormRule:
        return self

    def score(self, features: np.ndarray, labels: np.ndarray) -> np.ndarray:
        return -np.linalg.norm(features, axis=1)

    @staticmethod
    def held_out(features: np.ndarray, labels: np.ndarray, num_classes: int) -> np.ndarray:
        return -np.linalg.norm(features, axis=1)


class MahalanobisRule:
    """The shipped body rule's distance (``ml.openset.rejection.BodyRule``), on any features."""

    name = "mahalanobis"

    def fit(self, features: np.ndarray, labels: np.ndarray, num_classes: int) -> MahalanobisRule:
        self.rule = BodyRule.fit(features, labels, num_classes)
        return self

    def score(self, features: np.ndarray, labels: np.ndarray) -> np.ndarray:
        return np.nan_to_num(self.rule.distances(features, labels), nan=np.inf)

    @staticmethod
    def held_out(features: np.ndarray, labels: np.ndarray, num_classes: int) -> np.ndarray:
        return held_out_distances(features, labels, num_classes)


class PerClassRule:
    """Not shipped (a candidate): each class its own covariance, ``(1 - alpha) * own + alpha *
    shared`` (both Ledoit-Wolf), a regularised quadratic discriminant's distance."""

    alpha = 0.0

    @property
    def name(self) -> str:
        return f"per-class mahalanobis (alpha {self.alpha:g})"

    def fit(self, features: np.ndarray, labels: np.ndarray, num_classes: int) -> PerClassRule:
        from sklearn.covariance import LedoitWolf

        self.means = {c: features[labels == c].mean(axis=0) for c in np.unique(labels)}
        shared = LedoitWolf().fit(features - np.stack([self.means[c] for c in labels])).covariance_
        self.precisions = {}
        for c, mean in self.means.items():
            own = LedoitWolf().fit(features[labels == c] - mean).covariance_
            self.precisions[c] = np.linalg.pinv((1 - self.alpha) * own + self.alpha * shared)
        return self

    def score(self, features: np.ndarray, labels: np.ndarray) -> np.ndarray:
        out = np.full(len(features), np.inf)
        for c, mean in self.means.items():
            pick = labels == c
            d = features[pick] - mean
            out[pick] = np.einsum("nd,de,ne->n", d, self.precisions[c], d)
        return out

    @classmethod
    def held_out(cls, features: np.ndarray, labels: np.ndarray, num_classes: int) -> np.ndarray:
        fold = contiguous_folds(labels)  # as the shipped rule's
        out = np.full(len(labels), np.nan)
        for k in range(4):
            held = fold == k
            out[held] = cls().fit(features[~held], labels[~held], num_classes).score(
                features[held], labels[held])
        return out


class HalfSharedRule(PerClassRule):
    alpha = 0.5


class ClassScaledRule(MahalanobisRule):
    """The shipped body rule (since 2026-12-20): the distance over its class's median held-out
    distance (``ml.openset.rejection.class_scales``), a threshold per class."""

    name = "class-scaled mahalanobis"

    def fit(self, features: np.ndarray, labels: np.ndarray, num_classes: int) -> ClassScaledRule:
        fitted = BodyRule.fit(features, labels, num_classes)
        scales = class_scales(held_out_distances(features, labels, num_classes), labels, num_classes)
        self.rule = BodyRule(fitted.means, fitted.precision, scales)
        return self

    @classmethod
    def held_out(cls, features: np.ndarray, labels: np.ndarray, num_classes: int) -> np.ndarray:
        held = held_out_distances(features, labels, num_classes)
        return held / class_scales(held, labels, num_classes)[labels - 1]


# (what the rule sees, the rule): F(x) is the box head's feature (the paper's), "body" the
# detector's coarsest body map under the box (ml.detector.features.pool_body). norm of F and
# class-scaled mahalanobis of body at q = 0.01 are what evaluate.unknown_rule norm / body_mahalanobis
# ship (mahalanobis of body: with unknown_per_class_threshold false, the default until 2026-12-20).
# "body" is the shipped features (mean and max over the box's cells since 2026-12-20); "body mean"
# their first half, the averaged map alone, as the rule was fitted until then.
RULES = (("F", NormRule), ("F", MahalanobisRule), ("body", MahalanobisRule), ("body", PerClassRule),
         ("body", HalfSharedRule), ("body mean", ClassScaledRule), ("body", ClassScaledRule))
SPACES = ("F", "body", "body mean")


# ---------------------------------------------------------------------------- detections
def _detections(model, manifest: pd.DataFrame, root: Path, split: str, roles: Sequence[str]):
    """Predictions of ``split``'s images holding rows of ``roles``, each with ``F`` (F(x)) and
    ``body`` (``body_features``), and ``path``; their targets."""
    rows = manifest[(manifest["split"] == split) & manifest["role"].isin(roles)]
    records = image_records(rows, list(model.classes), other_known="unknown")
    dataset = DetectionDataset(records, root, include_unknown=True)
    preds, targets, _ = predict_dataset(model, dataset, features=True)
    for p, record in zip(preds, records, strict=True):
        p["F"], p["body"], p["path"] = p.pop("features"), p["body_features"], root / record.image
        p["body mean"] = p["body"][:, : p["body"].shape[1] // 2]
    return preds, targets


def true_positives(preds, targets) -> dict[str, np.ndarray]:
    """Per true positive at score >= 0.5, in the images' order: each of :data:`SPACES`, ``labels``."""
    out: dict[str, list] = {key: [] for key in (*SPACES, "labels")}
    for p, t in zip(preds, targets, strict=True):
        tp = (p["scores"] >= KNOWN_SCORE) & own_class_matches(p, t)
        for key in out:
            out[key].append(p[key][tp].numpy())
    return {k: np.concatenate(v) for k, v in out.items()}


def _keeps(pred: dict, space: str, rule, threshold: float, min_score: float) -> torch.Tensor:
    keep = pred["scores"] >= min_score
    if keep.any():
        scored = rule.score(pred[space].numpy(), pred["labels"].numpy())
        keep &= torch.from_numpy(scored <= threshold)
    return keep


def known_recall(preds, targets, space: str, rule, threshold: float) -> float:
    """Share of the known test boxes found by a same-class detection at score >= 0.5 (IoU 0.5)
    that the rule keeps (its score <= ``threshold``)."""
    found = total = 0
    for p, t in zip(preds, targets, strict=True):
        gt_boxes, gt_labels = t["boxes"].float().reshape(-1, 4), t["labels"].reshape(-1)
        total += len(gt_boxes)
        keep = _keeps(p, space, rule, threshold, KNOWN_SCORE)
        if keep.any() and len(gt_boxes):
            iou = box_iou(p["boxes"][keep], gt_boxes)
            same = p["labels"][keep].view(-1, 1) == gt_labels.view(1, -1)
            found += int(((iou >= 0.5) & same).any(dim=0).sum())
    return found / max(total, 1)


def unknown_fp_rate(preds, space: str, rule, threshold: float) -> float:
    """Known-class detections at score >= 0.8 that the rule keeps, per image."""
    kept = sum(int(_keeps(p, space, rule, threshold, UNKNOWN_SCORE).sum()) for p in preds)
    return kept / max(len(preds), 1)


# ---------------------------------------------------------------------------- one model
def _model(data: str, seed: int, max_steps: int, manifest: pd.DataFrame, root: Path, classes):
    out = CACHE / f"{data}-seed{seed}-{max_steps}steps"
    ckpt = out / "last.pt"
    if not ckpt.is_file():
        size = {"min_size": 256, "max_size": 256} if data == "eth80" else {"min_size": 240,
                                                                           "max_size": 320}
        train = TrainParams(time_budget_s=3600.0, max_steps=max_steps, seed=seed, val_fraction=0.0,
                            eval_every_s=1e9)
        print(f"training the standard model on {data}, seed {seed}, {max_steps} steps ...",
              flush=True)
        train_with_loss(classes, manifest, root, ModelParams(**size), train,
                        LossParams(kind="standard"), out)
    return load_checkpoint(ckpt)


def score_model(data: str, seed: int, max_steps: int, quantiles: Sequence[float]) -> dict[str, Any]:
    fruit = SHARED_DATA / "fruit-detection"
    manifest, root = open_set_data(data, CACHE / f"{data}-data-seed{seed}", SimParams(), seed,
                                   ETH80, real_unknowns=fruit if fruit.is_dir() else None)
    classes = list(SIM_KNOWN if data == "sim" else ETH80_KNOWN)
    model = _model(data, seed, max_steps, manifest, root, classes)
    torch.set_num_threads(os.cpu_count() or 1)
    fit_preds, fit_targets = _detections(model, manifest, root, "train", ["known"])
    tps = true_positives(fit_preds, fit_targets)
    known_preds, known_targets = _detections(model, manifest, root, "test", ["known"])
    sets = _unknown_sets(model, manifest, root)
    _sheet(f"{data} seed {seed}", model, fit_body_rule(fit_preds, fit_targets, len(classes), "train"),
           [known_preds, *sets.values()], RESULTS / f"openset_rejection_{data}_seed{seed}.jpg")
    result: dict[str, Any] = {
        "data": data, "seed": seed, "steps": max_steps, "fit_true_positives": len(tps["labels"]),
        "unknown_images": {k: len(v) for k, v in sets.items()}, "rules": []}
    result["none"] = _row("none", "F", NormRule(), "", np.inf, known_preds, known_targets, sets, None)
    base = result["none"]["known_recall"]
    k = len(classes)
    for space, rule_cls in RULES:
        rule = rule_cls().fit(tps[space], tps["labels"], k)
        held = rule_cls.held_out(tps[space], tps["labels"], k)
        held = held[np.isfinite(held)]
        name = f"{rule.name} of {space}"
        for q in quantiles:
            thr = float(np.quantile(held, 1 - q)) if q > 0 else float(held.max())
            result["rules"].append(_row(name, space, rule, f"held-out q={q:g}", thr, known_preds,
                                        known_targets, sets, base))
        result["rules"].append(_best_row(name, space, rule, known_preds, known_targets, sets, base))
    return result


def _sheet(title: str, model, rule: dict | None, groups: Sequence[Sequence[dict]], out: Path) -> None:
    """Four pictures of each group (known test objects, then each unknown set) with the shipped
    rule (``fit_body_rule`` at q = 0.01) applied: what it reports as unknown is drawn in black."""
    shown = [p for group in groups for p in group[:4]]
    marked = [label_unknowns({k: v for k, v in p.items() if k != "path"}, rule, "report")
              for p in shown]
    detections_sheet([p["path"] for p in shown], marked, model.classes, out, UNKNOWN_SCORE)
    print(f"{title}: detections sheet {out}", flush=True)


def _unknown_sets(model, manifest: pd.DataFrame, root: Path) -> dict[str, list]:
    """Per unknown set: the predictions on its test images that show no known object."""
    test_unknown = manifest[(manifest["split"] == "test") & (manifest["role"] == "unknown")]
    known_images = set(manifest.loc[manifest["role"] == "known", "image"])
    sets = {}
    for name, group in test_unknown.groupby("unknown_set", sort=False):
        only = group[~group["image"].isin(known_images)]
        sets[str(name)] = _detections(model, manifest.loc[only.index], root, "test", ["unknown"])[0]
    return sets


def _row(name: str, space: str, rule, point: str, thr: float, known_preds, known_targets, sets,
         base_recall: float | None) -> dict:
    recall = known_recall(known_preds, known_targets, space, rule, thr)
    return {"rule": name, "point": point, "threshold": thr, "known_recall": recall,
            "recall_drop": 0.0 if base_recall is None else base_recall - recall,
            "unknown_fp_per_image": {k: unknown_fp_rate(v, space, rule, thr) for k, v in sets.items()}}


def _best_row(name: str, space: str, rule, known_preds, known_targets, sets, base: float) -> dict:
    """The lowest threshold on the test's own known scores that keeps the drop within 2 points."""
    scores = np.sort(np.concatenate([rule.score(p[space].numpy(), p["labels"].numpy())
                                     for p in known_preds if len(p["scores"])]))
    for thr in scores[np.isfinite(scores)]:
        if base - known_recall(known_preds, known_targets, space, rule, float(thr)) <= MAX_RECALL_DROP:
            return _row(name, space, rule, "best on test", float(thr), known_preds, known_targets,
                        sets, base)
    return _row(name, space, rule, "best on test", float("inf"), known_preds, known_targets, sets, base)


# ---------------------------------------------------------------------------- report
def table(result: dict[str, Any]) -> str:
    sets = list(result["unknown_images"])
    head = ("| rule | threshold at | known recall (drop, points) | "
            + " | ".join(f"{s} ({result['unknown_images'][s]} img)" for s in sets) + " |")
    lines = [f"**{result['data']}, seed {result['seed']}** ({result['steps']} steps; "
             f"{result['fit_true_positives']} training true positives fit the rules)", "", head,
             "|" + "---|" * (3 + len(sets))]
    for r in [result["none"], *result["rules"]]:
        lines.append(f"| {r['rule']} | {r['point']} | {r['known_recall']:.3f} "
                     f"({100 * r['recall_drop']:+.1f}) | "
                     + " | ".join(f"{r['unknown_fp_per_image'][s]:.2f}" for s in sets) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.openset_rejection", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="eth80,sim")
    ap.add_argument("--seeds", default="0,1")
    ap.add_argument("--max-steps", type=int, default=250)
    ap.add_argument("--quantiles", default="0,0.01,0.05",
                    help="of the held-out training scores; 0: their maximum")
    ap.add_argument("--out", default=str(RESULTS / "openset_rejection.json"))
    args = ap.parse_args(argv)
    quantiles = [float(q) for q in args.quantiles.split(",") if q]
    started = time.perf_counter()
    results = []
    for data in [d for d in args.data.split(",") if d]:
        for seed in [int(s) for s in args.seeds.split(",") if s]:
            results.append(score_model(data, seed, args.max_steps, quantiles))
            print("\n" + table(results[-1]) + "\n", flush=True)
    report = {"machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
              "goal": {"unknown_fp_per_image": 0.10, "max_recall_drop": MAX_RECALL_DROP},
              "results": results, "seconds": round(time.perf_counter() - started, 1)}
    out = write_result(Path(args.out), report)
    out.with_suffix(".md").write_text("\n\n".join(table(r) for r in results) + "\n")
    print(f"wrote {out}")
    return report


if __name__ == "__main__":
    main()
