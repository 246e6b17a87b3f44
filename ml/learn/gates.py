"""Judging a candidate against the champion: the gate images, the forgetting table, the gates.

Old classes are judged on a bounded, deterministic subset of the test split (``per_class``
images of each class, lowest sha256 first) so that a registration's evaluation takes seconds.
Champion and candidate are scored on the very same images; the champion's detections are cached
per model version (:class:`PredictionCache`), so only the images it has not seen yet (the new
object's held-out views) cost it an inference.
"""

from __future__ import annotations

import json
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path

import pandas as pd
import torch

from ml.config import RegistryParams, unknown_fp_allowance
from ml.dataset.fsutil import atomic_write_text
from ml.registry import GateResult

TABLE_COLUMNS = ("class", "status", "champion_ap50", "candidate_ap50", "drop", "n_gt")


def gate_images(manifest: pd.DataFrame, classes: Sequence[str], per_class: int) -> list[str]:
    """Test images to judge on: for each class, its ``per_class`` test images with the lowest
    sha256 (stable as data is added), plus as many unknown-object test images; sorted."""
    test = manifest[manifest["split"] == "test"]
    chosen: set[str] = set()
    for name in classes:
        rows = test[(test["role"] == "known") & (test["class_name"] == name)]
        chosen.update(rows.sort_values("sha256").drop_duplicates("image")["image"].head(per_class))
    unknown = test[test["role"] == "unknown"].sort_values("sha256").drop_duplicates("image")
    chosen.update(unknown["image"].head(per_class))
    return sorted(chosen)


def unknown_gate_images(manifest: pd.DataFrame, max_images: int) -> list[str]:
    """Up to ``max_images`` images showing only unknown objects (role ``unknown``, any split:
    the seed's are trained on as background), lowest sha256 first; sorted."""
    if max_images <= 0:
        return []
    has_known = set(manifest.loc[manifest["role"] == "known", "image"])
    rows = manifest[(manifest["role"] == "unknown") & ~manifest["image"].isin(has_known)]
    return sorted(rows.sort_values("sha256").drop_duplicates("image")["image"].head(max_images))


def registration_gate_images(manifest: pd.DataFrame, classes: Sequence[str], max_images: int,
                             unknown_images: int = 0) -> list[str]:
    """:func:`gate_images` with ``max_images`` (``learn.old_eval_max_images``) shared out over
    the classes, but at least one each: with more classes than ``max_images`` every class is
    still judged; plus ``unknown_images`` (``learn.unknown_eval_max_images``) of
    :func:`unknown_gate_images`. The one rule that base training (priming the cache) and
    registrations use."""
    chosen = set(gate_images(manifest, classes, max(1, max_images // max(len(classes), 1))))
    return sorted(chosen | set(unknown_gate_images(manifest, unknown_images)))


def sheet_images(manifest: pd.DataFrame, images: Sequence[str], new_classes: Sequence[str],
                 new_n: int = 8, old_n: int = 4) -> list[str]:
    """The gate images a registration's detections sheet shows: up to ``new_n`` of the new
    classes' held-out views, then up to ``old_n`` of the others, in gate order."""
    new = set(manifest.loc[manifest["class_name"].isin(new_classes), "image"])
    return ([i for i in images if i in new][:new_n] + [i for i in images if i not in new][:old_n])


def forgetting_table(
    candidate: Mapping[str, float],
    champion: Mapping[str, float],
    new_classes: Iterable[str],
    n_gt: Mapping[str, int] | None = None,
) -> pd.DataFrame:
    """One row per candidate class: status (new/old), champion and candidate AP50, the drop
    (champion - candidate, old classes only) and the ground-truth box count."""
    new = set(new_classes)
    rows = []
    for name, ap in candidate.items():
        before = None if name in new else champion.get(name)
        rows.append({
            "class": name, "status": "new" if name in new else "old",
            "champion_ap50": before, "candidate_ap50": float(ap),
            "drop": None if before is None else round(float(before) - float(ap), 4),
            "n_gt": int((n_gt or {}).get(name, 0)),
        })
    return pd.DataFrame(rows, columns=list(TABLE_COLUMNS))


def learn_description(table: pd.DataFrame, gate: GateResult, data_version: str) -> str:
    """The one line a registration's version (and its run) carries in MLflow: the classes
    added, the verdict, their AP50, the worst old drop and the data version, e.g. ``added
    tomato: held back (old class cow ...); tomato AP50 0.97; worst old drop cow -12.5 points;
    data 3f2a9c01``."""
    new = table[table["status"] == "new"]
    old = table[(table["status"] == "old") & table["drop"].notna()]
    verdict = "promoted" if gate.passed else f"held back ({gate.describe()})"
    aps = ", ".join(f"{r['class']} AP50 {r['candidate_ap50']:.2f}" for _, r in new.iterrows())
    worst = (f"worst old drop {old.loc[old['drop'].idxmax(), 'class']} "
             f"{-100 * old['drop'].max():+.1f} points" if len(old) else "no old class")
    added = ", ".join(new["class"]) or "no class"
    return f"added {added}: {verdict}; {aps or 'no new class'}; {worst}; data {data_version[:8]}"


def learn_gate(table: pd.DataFrame, gates: RegistryParams,
               unknown_fp: tuple[int, int, int] | None = None) -> GateResult:
    """Every new class reaches ``new_class_min_ap50``; no old class drops more than
    ``max_old_class_drop`` AP50; with ``unknown_fp`` = (champion's, candidate's unknown false
    positives at score >= 0.8, unknown objects judged), the candidate makes at most
    ``max_unknown_fp_increase`` more. One reason per failed gate."""
    reasons = []
    if unknown_fp is not None:
        before, after, n_objects = unknown_fp
        allowed = unknown_fp_allowance(gates.max_unknown_fp_increase, n_objects)
        if after - before > allowed:
            reasons.append(f"unknown objects: {after} false positives at score >= 0.8 on "
                           f"{n_objects} (champion {before}; allowed +{allowed:g})")
    for row in table.to_dict("records"):
        name, ap, drop = row["class"], row["candidate_ap50"], row["drop"]
        if row["status"] == "new" and ap < gates.new_class_min_ap50:
            reasons.append(f"new class {name}: AP50 {ap:.3f} < gate {gates.new_class_min_ap50:.3f}")
        elif row["status"] == "old" and drop is not None and not pd.isna(drop) \
                and drop > gates.max_old_class_drop:
            reasons.append(f"old class {name}: AP50 fell {drop:.3f} ({row['champion_ap50']:.3f} -> "
                           f"{ap:.3f}) > allowed {gates.max_old_class_drop:.3f}")
    return GateResult(not reasons, tuple(reasons))


class PredictionCache:
    """A model version's detections per image (``.objreg/cache/predictions/<model>-v<N>.json``),
    so a registration runs only its candidate on the gate images the champion has already
    seen. Detections are stored unthresholded, as :func:`ml.evaluation.predict_dataset` gives
    them; labels are 1-based into that model's class list (stored beside them)."""

    def __init__(self, folder: Path, model_name: str, version: str) -> None:
        self.path = Path(folder) / f"{model_name}-v{version}.json"
        try:
            saved = json.loads(self.path.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            saved = {}
        self.classes: list[str] = list(saved.get("classes", []))
        self.images: dict[str, dict[str, list]] = dict(saved.get("images", {}))

    def lookup(self, images: Sequence[str], classes: Sequence[str]) -> dict[str, dict[str, torch.Tensor]]:
        """The cached predictions of those ``images`` (when the cache's classes are ``classes``)."""
        if self.classes != list(classes):
            return {}
        return {name: _as_tensors(self.images[name]) for name in images if name in self.images}

    def store(self, classes: Sequence[str], predictions: Mapping[str, Mapping[str, torch.Tensor]]) -> None:
        if self.classes != list(classes):
            self.classes, self.images = list(classes), {}
        for name, p in predictions.items():
            self.images[name] = {k: p[k].tolist() for k in ("boxes", "labels", "scores")}
        self.path.parent.mkdir(parents=True, exist_ok=True)
        atomic_write_text(self.path, json.dumps({"classes": self.classes, "images": self.images}))


def _as_tensors(saved: Mapping[str, list]) -> dict[str, torch.Tensor]:
    return {"boxes": torch.tensor(saved["boxes"], dtype=torch.float32).reshape(-1, 4),
            "labels": torch.tensor(saved["labels"], dtype=torch.int64),
            "scores": torch.tensor(saved["scores"], dtype=torch.float32)}
