"""Which rule tells an unknown object from a known one, on a standard-loss model that detects.

    python -m benchmarks.openset_rejection [--data eth80,sim] [--seeds 0,1] [--max-steps 250]

The open-set issue's service goal: with the rule on, at most 0.10 known-class detections at
score >= 0.8 per image of an unknown object, while known-class recall (score >= 0.5, IoU 0.5)
falls by no more than 2 points. Each data source is the open-set experiment's
(``ml.openset.data``: ETH-80 apple/cup/car with cow as background and pear unseen; the sim's
apple/tomato/lime with kiwi and ficus unseen; both with the fruit-detection photos of kinds
the model never saw). One standard-loss model per data source and seed is trained (cached in
``benchmarks/results/cache/openset/``), then every rule is scored on the same detections:

* ``norm``: ||F(x)|| below a threshold (the rule ``objreg detect`` applies today);
* ``mahalanobis``: the squared Mahalanobis distance of F(x) to the mean of its predicted class,
  one covariance shared by the classes (Ledoit-Wolf shrinkage, scikit-learn) above a threshold
  (Lee et al. 2018's score on the detector's RoI features);
* ``cosine``: one minus the cosine similarity of F(x) to its predicted class's mean.

Each rule is fitted on the true-positive detections of the training images (known classes,
score >= 0.5) and its threshold set at the quantile ``q`` of those images' scores
(``--quantiles``). Besides, the table gives each rule's best operating point on the test itself
(the threshold that keeps the recall drop within 2 points): how separable the two are at all,
not a figure a fitted rule can claim. Prints tables; writes
``benchmarks/results/openset_rejection.json``.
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
from sklearn.covariance import LedoitWolf
from torchvision.ops import box_iou

from benchmarks.common import RESULTS, write_result
from ml.config import LossParams, ModelParams, SimParams, TrainParams
from ml.detector.checkpoint import load_checkpoint
from ml.engine.data import DetectionDataset, image_records
from ml.openset.data import ETH80_KNOWN, SIM_KNOWN, open_set_data
from ml.openset.experiment import train_with_loss

REPO = Path(__file__).resolve().parents[1]
SHARED = REPO.parent / "shared" / "data"
CACHE = RESULTS / "cache" / "openset"
KNOWN_SCORE, UNKNOWN_SCORE, MAX_RECALL_DROP = 0.5, 0.8, 0.02


# ---------------------------------------------------------------------------- the rules
class NormRule:
    """||F(x)||: small means unknown (the score is its negative)."""

    name = "norm"

    def fit(self, features: np.ndarray, labels: np.ndarray) -> NormRule:
        return self

    def score(self, features: np.ndarray, labels: np.ndarray) -> np.ndarray:
        return -np.linalg.norm(features, axis=1)


class MahalanobisRule:
    """Squared Mahalanobis distance to the predicted class's mean, one shared covariance
    (Ledoit-Wolf shrinkage)."""

    name = "mahalanobis"

    def fit(self, features: np.ndarray, labels: np.ndarray) -> MahalanobisRule:
        self.means = {c: features[labels == c].mean(axis=0) for c in np.unique(labels)}
        centred = features - np.stack([self.means[c] for c in labels])
        self.precision = LedoitWolf().fit(centred).precision_
        return self

    def score(self, features: np.ndarray, labels: np.ndarray) -> np.ndarray:
        out = np.full(len(features), np.inf)  # a class without training objects: unknown
        for c, mean in self.means.items():
            pick = labels == c
            d = features[pick] - mean
            out[pick] = np.einsum("nd,de,ne->n", d, self.precision, d)
        return out


class NearestRule:
    """One minus the cosine similarity to the nearest training object of the predicted class."""

    name = "nearest"

    def fit(self, features: np.ndarray, labels: np.ndarray) -> NearestRule:
        unit = _unit(features)
        self.refs = {c: unit[labels == c] for c in np.unique(labels)}
        return self

    def score(self, features: np.ndarray, labels: np.ndarray) -> np.ndarray:
        out = np.full(len(features), 2.0)
        unit = _unit(features)
        for c, refs in self.refs.items():
            pick = labels == c
            if pick.any():
                out[pick] = 1 - (unit[pick] @ refs.T).max(axis=1)
        return out


def _unit(x: np.ndarray) -> np.ndarray:
    return x / (np.linalg.norm(x, axis=1, keepdims=True) + 1e-12)


# (what the rule sees, the rule): F(x) is the box head's feature (the paper's), "body" the
# detector's stride-32 body map under the box (RoIAlign 7x7, averaged)
RULES = (("F", NormRule), ("F", MahalanobisRule), ("body", MahalanobisRule), ("body", NearestRule))


# ---------------------------------------------------------------------------- detections
@torch.inference_mode()
def _detections(model, manifest: pd.DataFrame, root: Path, split: str, roles: Sequence[str],
                batch_size: int = 4):
    """Predictions of ``split``'s images holding rows of ``roles``, each with ``F`` (F(x)) and
    ``body`` (the body's last map under the box); their targets and image names."""
    from torchvision.ops import roi_align

    from ml.detector.features import compute_body_features
    from ml.evaluation import _predicting, _to_prediction

    rows = manifest[(manifest["split"] == split) & manifest["role"].isin(roles)]
    records = image_records(rows, list(model.classes), other_known="unknown")
    dataset = DetectionDataset(records, root, include_unknown=True)
    preds, targets = [], []
    with _predicting(model):
        for start in range(0, len(dataset), batch_size):
            items = [dataset[i] for i in range(start, min(len(dataset), start + batch_size))]
            maps = compute_body_features(model, [im for im, _ in items])
            for item, out, (_, target) in zip(maps, model(maps), items, strict=True):
                p = _to_prediction(out, model.classes, 0.0, features=True)
                scale = torch.tensor([item.image_size[1] / item.original_size[1],
                                      item.image_size[0] / item.original_size[0]] * 2)
                last = item.maps[-1][None]
                pooled = roi_align(last, [p["boxes"] * scale], 7, last.shape[-1] / item.padded_size[1],
                                   sampling_ratio=2, aligned=True)
                p["body"] = pooled.mean(dim=(2, 3))
                p["F"] = p.pop("features")
                preds.append(p)
                targets.append(target)
    return preds, targets, [r.image for r in records]


def _matched(pred: dict, target: dict) -> torch.Tensor:
    """Per detection: does it overlap (IoU >= 0.5) a box of its own class."""
    gt_boxes, gt_labels = target["boxes"].float().reshape(-1, 4), target["labels"].reshape(-1)
    if len(pred["boxes"]) == 0 or len(gt_boxes) == 0:
        return torch.zeros(len(pred["boxes"]), dtype=torch.bool)
    same = pred["labels"].view(-1, 1) == gt_labels.view(1, -1)
    return ((box_iou(pred["boxes"], gt_boxes) >= 0.5) & same).any(dim=1)


def true_positives(preds, targets, names, by_folder: bool) -> dict[str, np.ndarray]:
    """Per true positive at score >= 0.5: ``F``, ``body``, ``labels`` and ``group`` (with
    ``by_folder`` the image's folder, an ETH-80 instance; else the image)."""
    out: dict[str, list] = {"F": [], "body": [], "labels": [], "group": []}
    for p, t, name in zip(preds, targets, names, strict=True):
        tp = (p["scores"] >= KNOWN_SCORE) & _matched(p, t)
        out["F"].append(p["F"][tp].numpy())
        out["body"].append(p["body"][tp].numpy())
        out["labels"].append(p["labels"][tp].numpy())
        out["group"].append(np.full(int(tp.sum()), str(Path(name).parent) if by_folder else name))
    return {k: np.concatenate(v) for k, v in out.items()}


def held_out_scores(rule_cls, space: str, tps: dict[str, np.ndarray], folds: int = 4) -> np.ndarray:
    """Each training true positive's score under a rule fitted without its group's fold (ETH-80:
    an instance of each class): what an object the rule never saw scores, the threshold's
    calibration."""
    groups = np.unique(tps["group"])
    fold_of = {g: i % folds for i, g in enumerate(groups)}
    fold = np.array([fold_of[g] for g in tps["group"]])
    out = np.empty(len(fold))
    for k in range(folds):
        held = fold == k
        rule = rule_cls().fit(tps[space][~held], tps["labels"][~held])
        out[held] = rule.score(tps[space][held], tps["labels"][held])
    return out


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
    fruit = SHARED / "fruit-detection"
    manifest, root = open_set_data(data, CACHE / f"{data}-data-seed{seed}", SimParams(), seed,
                                   SHARED / "eth80", real_unknowns=fruit if fruit.is_dir() else None)
    classes = list(SIM_KNOWN if data == "sim" else ETH80_KNOWN)
    model = _model(data, seed, max_steps, manifest, root, classes)
    torch.set_num_threads(os.cpu_count() or 1)
    tps = true_positives(*_detections(model, manifest, root, "train", ["known"]),
                         by_folder=data == "eth80")
    known_preds, known_targets, _ = _detections(model, manifest, root, "test", ["known"])
    sets = _unknown_sets(model, manifest, root)
    result: dict[str, Any] = {
        "data": data, "seed": seed, "steps": max_steps, "fit_true_positives": len(tps["labels"]),
        "fit_groups": len(np.unique(tps["group"])),
        "unknown_images": {k: len(v) for k, v in sets.items()}, "rules": []}
    result["none"] = _row("none", "F", NormRule(), "", np.inf, known_preds, known_targets, sets, None)
    base = result["none"]["known_recall"]
    for space, rule_cls in RULES:
        rule = rule_cls().fit(tps[space], tps["labels"])
        held = held_out_scores(rule_cls, space, tps)
        name = f"{rule.name} of {space}"
        for q in quantiles:
            thr = float(np.quantile(held, 1 - q)) if q > 0 else float(held.max())
            result["rules"].append(_row(name, space, rule, f"held-out q={q:g}", thr, known_preds,
                                        known_targets, sets, base))
        result["rules"].append(_best_row(name, space, rule, known_preds, known_targets, sets, base))
    return result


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
             f"{result['fit_true_positives']} training true positives in {result['fit_groups']} "
             "groups fit the rules)", "", head, "|" + "---|" * (3 + len(sets))]
    for r in [result["none"], *result["rules"]]:
        lines.append(f"| {r['rule']} | {r['point']} | {r['known_recall']:.3f} "
                     f"({100 * r['recall_drop']:+.1f}) | "
                     + " | ".join(f"{r['unknown_fp_per_image'][s]:.2f}" for s in sets) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.openset_rejection", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="eth80,sim")
    ap.add_argument("--seeds", default="0")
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
