"""Base training on real photographs, judged by ETH-80 instance folds, recipe against recipe.

    python -m benchmarks.real_folds [--budget 180] [--folds 1,2,3,4,5]
                                    [--recipes default,plain,scratch] [--probe-every 60]

Each ETH-80 category has five object instances. Fold ``k`` trains on the other four instances
of all five categories (apple, car, cow, cup, pear: 820 views) and tests on each category's
``k``-th instance (205 views no model saw). One instance alone is a poor judge (car5 and cow5
are odd ones), hence every fold, and the mean and spread over them. The recipes run one after
the other in the same process, on the same folds and for the same seconds (budget = training
plus the test probes, whose time the step figures leave out):

* ``default``: objreg's ``params.yaml`` as it stands;
* ``plain``: the plain torchvision recipe: ``fasterrcnn_mobilenet_v3_large_320_fpn``'s layout
  (MobileNetV3 FPN, two-MLP head of 1024, five anchor sizes on every map) from random weights,
  256 px, SGD lr 0.02, 50 warm-up steps and a cosine decay, batch 4, horizontal flip only, RPN
  300/150 proposals, 64 RoIs per image;
* ``scratch``: ``params.yaml`` with the from-scratch MobileNetV3 backbone of earlier releases.

Prints a line per fold and recipe, then a summary table; writes
``benchmarks/results/real_folds.json``. The data are read from ``../shared/data/eth80`` (never
copied).
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path
from typing import Any

import pandas as pd
import yaml

from benchmarks.base_training import TestProbe
from benchmarks.common import ETH80, RESULTS, write_result
from ml.config import Params, load_params, with_overrides
from ml.dataset.schema import COLUMNS
from ml.detector.model import build_detector
from ml.engine.runner import train_detector

ROOT = Path(__file__).resolve().parents[1]
CATEGORIES = ("apple", "car", "cow", "cup", "pear")

# Layout and recipe of torchvision's fasterrcnn_mobilenet_v3_large_320_fpn, trained plainly.
PLAIN = {
    "model": {"backbone": "mobilenet_v3_large_fpn", "backbone_weights": None, "head": "mlp",
              "head_channels": 1024, "min_size": 256, "max_size": 341,
              "anchor_sizes": [32, 64, 128, 256, 512], "rpn_pre_nms_top_n_train": 300,
              "rpn_post_nms_top_n_train": 150, "rpn_pre_nms_top_n_test": 150,
              "rpn_post_nms_top_n_test": 150, "rpn_batch_size_per_image": 256,
              "box_batch_size_per_image": 64, "trainable_backbone_layers": None},
    "train": {"lr": 0.02, "warmup_steps": 50, "batch_size": 4, "hflip": 0.5, "vflip": 0.0,
              "rot90": False, "rotation_deg": 0.0, "scale_min": 1.0, "scale_max": 1.0,
              "color_jitter": 0.0, "grad_clip_norm": None},
}
SCRATCH = {"model": {"backbone": "mobilenet_v3_large_fpn", "backbone_weights": None,
                     "trainable_backbone_layers": None}}


def recipe_params(name: str, overrides: dict[str, dict] | None = None) -> Params:
    """The params of recipe ``name`` (``params.yaml`` with the recipe's overrides); ``overrides``
    change the ``default`` recipe only."""
    base = load_params(ROOT / "params.yaml")
    if name == "default" and overrides:
        return with_overrides(base, overrides)
    return {"default": base, "plain": with_overrides(base, PLAIN),
            "scratch": with_overrides(base, SCRATCH)}[name]


def fold_instances(boxes: pd.DataFrame, fold: int) -> set[str]:
    """Each category's ``fold``-th instance in numeric order (car's are 1, 2, 3, 5, 11: fold 4
    tests car5 and fold 5 car11)."""
    chosen = set()
    for _, rows in boxes.groupby("category"):
        names = sorted(rows["instance"].unique(), key=lambda n: int("".join(filter(str.isdigit, n))))
        chosen.add(names[fold - 1])
    return chosen


def fold_manifest(fold: int) -> pd.DataFrame:
    """Manifest rows of all ETH-80 views: each category's ``fold``-th instance is ``test``."""
    boxes = pd.read_csv(ETH80 / "boxes.csv")
    boxes = boxes[boxes["category"].isin(CATEGORIES)]
    test = boxes["instance"].isin(fold_instances(boxes, fold))
    return pd.DataFrame({
        "image": boxes["image"], "sha256": "", "width": boxes["width"], "height": boxes["height"],
        "class_name": boxes["category"], "class_id": 0, "role": "known", "x1": boxes["xmin"],
        "y1": boxes["ymin"], "x2": boxes["xmax"], "y2": boxes["ymax"], "box_source": "mask",
        "flags": "", "split": test.map({True: "test", False: "train"}), "session": "eth80",
        "added_at": ""})[list(COLUMNS)]


def run_fold(recipe: str, fold: int, budget: float, probe_every: float, target: float,
             overrides: dict[str, dict] | None = None) -> dict[str, Any]:
    """Train recipe ``recipe`` on fold ``fold`` for ``budget`` seconds; judge its instance."""
    params = recipe_params(recipe, overrides)
    train = with_overrides(params, {"train": {"time_budget_s": budget, "early_stop_patience": 1000,
                                              "eval_every_s": budget * 10}}).train
    manifest = fold_manifest(fold)
    probe = TestProbe(manifest, ETH80, probe_every, target=2.0)  # never stops the run
    model = build_detector(list(CATEGORIES), params.model)
    with tempfile.TemporaryDirectory() as tmp:
        result = train_detector(model, manifest, ETH80, train, out_dir=Path(tmp), hooks=[probe],
                                progress=False)
    final = probe.records[-1]  # the probe's last evaluation is of the model as training ended
    reached = next((r["train_s"] for r in probe.records if r["map50"] >= target), None)
    return {"recipe": recipe, "fold": fold, "map50": final["map50"],
            "per_class_ap50": final["per_class_ap50"], "time_to_target_s": reached,
            "steps": result.steps, "train_s": final["train_s"],
            "step_s": round(final["train_s"] / max(result.steps, 1), 3),
            "ms_per_image": final["ms_per_image"], "probes": probe.records}


def summarise(rows: list[dict[str, Any]]) -> dict[str, Any]:
    """Mean and spread over the folds of one recipe."""
    maps = [r["map50"] for r in rows]
    per_class = {c: round(statistics.mean(r["per_class_ap50"].get(c, 0.0) for r in rows), 4)
                 for c in CATEGORIES}
    reached = [r["time_to_target_s"] for r in rows]
    return {"folds": [r["fold"] for r in rows], "mean_map50": round(statistics.mean(maps), 4),
            "min_map50": min(maps), "max_map50": max(maps),
            "std_map50": round(statistics.pstdev(maps), 4), "mean_per_class_ap50": per_class,
            "worst_class": min(per_class, key=per_class.get),
            "time_to_target_s": None if None in reached else round(statistics.median(reached), 1),
            "step_s": round(statistics.median(r["step_s"] for r in rows), 3),
            "ms_per_image": round(statistics.median(r["ms_per_image"] for r in rows), 1)}


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=float, default=180.0, help="training seconds per fold")
    parser.add_argument("--folds", default="1,2,3,4,5")
    parser.add_argument("--recipes", default="default,plain,scratch")
    parser.add_argument("--probe-every", type=float, default=60.0)
    parser.add_argument("--target", type=float, default=0.9, help="mAP50 for 'time to target'")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a param of the default recipe (YAML value), repeatable")
    parser.add_argument("--tag", default="", help="suffix of the JSON file name")
    args = parser.parse_args(argv)
    overrides: dict[str, dict] = {}
    for item in args.set:
        key, _, value = item.partition("=")
        section, _, name = key.partition(".")
        overrides.setdefault(section, {})[name] = yaml.safe_load(value)
    if not (ETH80 / "boxes.csv").is_file():
        raise SystemExit(f"real_folds: {ETH80 / 'boxes.csv'} is missing (../shared/data/eth80)")
    folds = [int(f) for f in args.folds.split(",")]
    recipes = args.recipes.split(",")
    runs: dict[str, list[dict[str, Any]]] = {r: [] for r in recipes}
    for fold in folds:  # fold-major: a slow hour hits every recipe alike
        for recipe in recipes:
            row = run_fold(recipe, fold, args.budget, args.probe_every, args.target, overrides)
            runs[recipe].append(row)
            print(f"{recipe:8s} fold {fold}: mAP50 {row['map50']:.3f}  "
                  + "  ".join(f"{c} {v:.2f}" for c, v in row["per_class_ap50"].items())
                  + f"  ({row['steps']} steps, {row['step_s']:.2f} s/step)", flush=True)
    summary = {r: summarise(rows) for r, rows in runs.items()}
    print(f"\n| recipe | mean mAP50 (min-max) over folds {args.folds} | worst class | "
          f"time to {args.target} | s/step | ms/image |")
    print("|---|---|---|---|---|---|")
    for recipe, s in summary.items():
        worst = s["worst_class"]
        to_target = f"{s['time_to_target_s']:.0f} s" if s["time_to_target_s"] else "not in every fold"
        print(f"| {recipe} | {s['mean_map50']:.3f} ({s['min_map50']:.3f}-{s['max_map50']:.3f}) | "
              f"{worst} {s['mean_per_class_ap50'][worst]:.3f} | {to_target} | {s['step_s']:.2f} | "
              f"{s['ms_per_image']:.0f} |")
    result = {"budget_s": args.budget, "target_map50": args.target, "overrides": args.set,
              "summary": summary, "runs": runs}
    out = write_result(RESULTS / f"real_folds{'_' + args.tag if args.tag else ''}.json", result)
    print(f"wrote {out}")
    return result


if __name__ == "__main__":
    main()
