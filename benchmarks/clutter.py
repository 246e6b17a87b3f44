"""Clutter: a base trained on objects on a plain cloth, judged in real clutter it never saw.

    python -m benchmarks.clutter [--root DIR] [--variants plain,backgrounds,scenes]
                                 [--budget 300] [--scenes 120] [--set SECTION.KEY=VALUE ...]
                                 [--tag NAME]

Each variant is a base workspace made as an operator makes one (``objreg init --no-seed``;
ETH-80 instances 1-3 of the five classes imported as train, instance 4 as test; ``objreg
train-base --time-budget B``):

- ``plain``: that alone (the product's base before scenes);
- ``backgrounds``: plus four fifths of ``../shared/data/grocery-packages`` imported as
  background pictures (``objreg data import DIR --role background``), trained as background;
- ``scenes``: the same, and ``train.scene_p=0.5``: half the object pictures become scenes
  composed on those backgrounds (:mod:`ml.engine.scenes`).

Judged on pictures no variant trained on:

- **clutter**: the other fifth of the grocery photos (384x384), each with 2-4 objects of
  ETH-80's instance 5 of the five classes (never trained on) pasted by their true masks,
  110-190 px on their longer side, touching and partly hidden (an object left less than 40 % visible has no
  box); mAP50, recall and false detections at score >= 0.8 a scene;
- **unknown only**: those grocery photos as they are (cartons, hands, shelves): known-class
  detections at score >= 0.8 a picture;
- **plain**: instance 5's views on the plain cloth (the figures that must not get worse).

Prints the table; writes ``benchmarks/results/clutter[_TAG].json`` and, per variant, a sheet of
its detections at score >= 0.8 on 8 clutter scenes and 4 unknown-only photos
(``benchmarks/results/clutter_<variant>.jpg``).
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import time
from pathlib import Path
from typing import Any

from benchmarks.common import ETH80, RESULTS, SHARED_DATA, load_version, set_params, timed_run, write_result
from benchmarks.services import OBJREG

CLASSES = ("apple", "car", "cow", "cup", "pear")
TRAIN_INSTANCES, TEST_INSTANCE, UNSEEN_INSTANCE = (1, 2, 3), 4, 5
GROCERY = SHARED_DATA / "grocery-packages"
HELD_OUT_EVERY = 5  # every fifth grocery photo (sorted by name) is judged on, never trained on
SCENE_SIDE = 384
OBJECT_SIDE = (110 / SCENE_SIDE, 190 / SCENE_SIDE)  # the longer side, px of the 384 px scene
SCORE = 0.8
VARIANTS = {"plain": (False, []), "backgrounds": (True, []),
            "scenes": (True, ["train.scene_p=0.5"])}


def grocery_split() -> tuple[list[Path], list[Path]]:
    """``(train, held_out)`` grocery photos: every :data:`HELD_OUT_EVERY`-th is held out."""
    photos = sorted(GROCERY.glob("*.jpg"))
    held = set(photos[::HELD_OUT_EVERY])
    return [p for p in photos if p not in held], sorted(held)


def ensure_base(root: Path, variant: str, budget: float, extra: list[str],
                classes: tuple[str, ...] = CLASSES) -> Path:
    """The variant's base workspace of ``classes`` (kept when it has a model already); one
    without a class of :data:`CLASSES` is named ``<variant>-no-<class>``."""
    from benchmarks.first_try import eth80_rows
    from benchmarks.learn_object import _eth80_coco, _has_champion

    left_out = [c for c in CLASSES if c not in classes]
    ws = root / (f"{variant}-no-{'-'.join(left_out)}" if left_out else variant)
    if _has_champion(ws) or (ws / ".objreg" / "clutter-base-done").is_file():
        return ws
    if ws.exists():
        shutil.rmtree(ws)
    with_backgrounds, overrides = VARIANTS[variant]
    timed_run([OBJREG, "init", "--no-seed", str(ws)])
    set_params(ws, [*overrides, *extra])
    for split, instances in (("train", TRAIN_INSTANCES), ("test", (TEST_INSTANCE,))):
        coco = _eth80_coco(eth80_rows(classes, instances), root / f"{ws.name}-{split}.json")
        timed_run([OBJREG, "data", "import", str(coco), "--format", "coco", "--split", split,
                   "--session", f"eth80-{split}", "-w", str(ws)])
    if with_backgrounds:
        folder = root / "grocery-train"
        if not folder.is_dir():
            folder.mkdir(parents=True)
            for photo in grocery_split()[0]:
                (folder / photo.name).symlink_to(photo)
        timed_run([OBJREG, "data", "import", str(folder), "--role", "background", "--split", "train",
                   "--session", "grocery", "-w", str(ws)])
    started = time.perf_counter()
    # a base under registry.base_min_map50 is registered all the same (as challenger), and the
    # command then exits non-zero: judged here either way
    subprocess.run([OBJREG, "train-base", "--time-budget", str(budget), "-w", str(ws)],
                   timeout=3 * budget + 600, check=False)
    seconds = time.perf_counter() - started
    (ws / ".objreg" / "clutter-base-done").write_text(f"train-base {seconds:.0f}\n")
    return ws


def clutter_set(root: Path, n_scenes: int, seed: int = 0):
    """The judged pictures, written once under ``root/judged``: the clutter scenes, the
    unknown-only photos and the plain unseen views, as one manifest-like frame (split
    ``clutter``, ``unknown`` and ``plain``)."""
    import cv2
    import numpy as np
    import pandas as pd
    import torch

    from benchmarks.first_try import eth80_rows
    from ml.dataset.manifest import make_rows
    from ml.engine.scenes import compose, cut_out, scene_canvas
    from ml.image_io import read_image

    out = root / "judged"
    table = out / "truth.csv"
    if table.is_file():
        return pd.read_csv(table), out
    (out / "images").mkdir(parents=True, exist_ok=True)
    unseen = eth80_rows(CLASSES, (UNSEEN_INSTANCE,))
    generator = torch.Generator().manual_seed(seed)
    cutouts = []
    for row in unseen.itertuples():
        mask = cv2.imread(str(ETH80 / row.mask), cv2.IMREAD_GRAYSCALE) > 127
        cutouts.append(cut_out(read_image(ETH80 / row.image), mask, CLASSES.index(row.category) + 1))
    held = grocery_split()[1]
    rows = []
    for i in range(n_scenes):
        canvas = scene_canvas(read_image(held[i % len(held)]), SCENE_SIDE, generator=generator)
        count = 2 + int(torch.randint(3, (), generator=generator))
        chosen = [cutouts[int(k)] for k in torch.randint(len(cutouts), (count,), generator=generator)]
        image, boxes, labels = compose(canvas, chosen, size_range=OBJECT_SIDE, min_visible=0.4,
                                       generator=generator)
        name = f"images/scene_{i:04d}.png"
        _write(out / name, image)
        rows += make_rows(name, "", image.shape[-1], image.shape[-2],
                          [{"class_name": CLASSES[int(c) - 1], "x1": b[0], "y1": b[1], "x2": b[2], "y2": b[3]}
                           for b, c in zip(boxes.tolist(), labels.tolist(), strict=True)],
                          split="clutter", session="clutter", box_source="mask")
    for photo in held:
        image = read_image(photo)
        rows += make_rows(str(photo), "", image.shape[-1], image.shape[-2], [], split="unknown",
                          session="grocery", box_source="none")
    for row in unseen.itertuples():
        rows += make_rows(str(ETH80 / row.image), "", int(row.width), int(row.height),
                          [{"class_name": row.category, "x1": row.xmin, "y1": row.ymin,
                            "x2": row.xmax, "y2": row.ymax}], split="plain", session="eth80",
                          box_source="mask")
    frame = pd.DataFrame(rows)
    frame["class_id"] = np.where(frame["role"] == "known", 0, -1)
    frame.to_csv(table, index=False)
    return frame, out


def _write(path: Path, image) -> None:
    import cv2

    pixels = (image.permute(1, 2, 0).numpy() * 255).round().astype("uint8")
    cv2.imwrite(str(path), cv2.cvtColor(pixels, cv2.COLOR_RGB2BGR))


def register(base: Path, label: str, scene_p: float, budget: float | None) -> dict[str, Any]:
    """``objreg learn`` of ETH-80 ``label``'s captured instance (its views on the plain cloth)
    on a fresh copy of ``base``, with ``learn.scene_p`` at ``scene_p``: the copy, the wall
    seconds and the registration's summary."""
    from benchmarks.common import newest_summary
    from benchmarks.first_try import CAPTURED_INSTANCE, eth80_instance

    ws = base.with_name(f"{base.name}-{label}-p{scene_p:g}")
    if ws.exists():
        shutil.rmtree(ws)
    shutil.copytree(base, ws, symlinks=True, ignore=shutil.ignore_patterns("worker.json"))
    set_params(ws, [f"learn.scene_p={scene_p}"])
    captures = ETH80 / label / eth80_instance(label, CAPTURED_INSTANCE)
    budget_args = ["--time-budget", str(budget)] if budget else []
    started = time.perf_counter()
    subprocess.run([OBJREG, "learn", "--label", label, "--captures", str(captures), *budget_args,
                    "-w", str(ws)], check=True, timeout=3600)
    return {"workspace": ws, "wall_s": round(time.perf_counter() - started, 1),
            "summary": newest_summary(ws, label)}


def registration_row(registered: dict[str, Any], label: str, scene_p: float, truth,
                     data_root: Path) -> dict[str, Any]:
    """The registered model (champion or not) judged as a base is, with the verdict."""
    s = registered["summary"]
    version = str(s["registered"]["version"])
    training = s.get("training") or {}
    return {"variant": f"+{label}, learn.scene_p {scene_p:g}", "set": [f"learn.scene_p={scene_p}"],
            **judge(registered["workspace"], truth, data_root, version=version),
            "registration": {"promoted": bool(s["promoted"]), "alias": s["registered"]["alias"],
                             "gate": s["gate"], "wall_s": registered["wall_s"],
                             "steps": training.get("steps"), "train_s": training.get("seconds"),
                             "gate_new_ap50": s.get("new_ap50"),
                             "gate_worst_old_drop": s.get("worst_old_drop")}}


def judge(ws: Path, truth, data_root: Path, refit_rule: bool = False,
          version: str = "1") -> dict[str, Any]:
    """The workspace's model ``version`` (the base's first, champion or not) on the judged pictures,
    with the unknown-object rule off (its raw detections) and on (the detections its fitted
    rule calls unknown left out, as ``objreg detect --unknown drop`` does). ``refit_rule``:
    the rule fitted anew as base training fits it now, for a base trained before."""
    from ml.openset.rejection import describe_rule

    model, w, params = load_version(ws, version)
    if refit_rule:
        model.unknown_rejection = _refit_rule(w, params, model)
    figures: dict[str, Any] = {"rule": describe_rule(model.unknown_rejection),
                               "rule_fitted_on": model.unknown_rejection["fitted_on"]}
    for split in ("clutter", "plain", "unknown"):
        started = time.perf_counter()
        off, on = _judged(model, truth[truth["split"] == split], data_root)
        figures[split] = {**_figures(off, split), "rule_on": _figures(on, split),
                          "seconds": round(time.perf_counter() - started, 1)}
    figures["sheet"] = str(_sheet(model, truth, data_root, RESULTS / f"clutter_{ws.name}.jpg"))
    if version != "1":
        return figures
    return {**figures, "training": _training_summary(ws)}


def _refit_rule(w, params, model) -> dict[str, Any]:
    """``model``'s unknown rule fitted as ``objreg train-base`` fits it (the product's task)."""
    from ml.dataset.versioning import DataRepo
    from ml.engine.runner import training_scenes
    from ml.openset.rejection import fit_unknown_rejection

    manifest = DataRepo(w, params.workspace).manifest()
    scenes = training_scenes(manifest, model.classes, w.data_dir, params.train)
    return fit_unknown_rejection(model, manifest, w.data_dir, params.evaluate, group_transforms=scenes)


def _judged(model, frame, data_root: Path):
    """``(report with the rule off, report with it on)`` of ``model`` on ``frame``'s pictures."""
    import torch

    from ml.config import EvaluateParams
    from ml.engine.data import image_records
    from ml.evaluation import evaluate_predictions, predict
    from ml.openset.rejection import unknown_mask

    records = image_records(frame, model.classes, other_known="unknown")
    predictions = predict(model, [data_root / r.image for r in records])
    kept = []
    for p in predictions:
        known = ~unknown_mask(p, model.unknown_rejection)
        kept.append({k: p[k][known] for k in ("boxes", "labels", "scores")})
    targets = [{"boxes": torch.as_tensor(r.boxes), "labels": torch.as_tensor(r.labels)} for r in records]
    backend = EvaluateParams().backend
    return tuple(evaluate_predictions(ps, targets, model.classes, score_threshold=SCORE, backend=backend,
                                      ap50_95=False) for ps in (predictions, kept))


def _figures(report, split: str) -> dict[str, Any]:
    if split == "unknown":
        return {"known_per_picture": round(float(report.per_image["n_det"].mean()), 3),
                "pictures": int(report.summary["n_images"])}
    per_class = report.per_class.set_index("class")
    return {"map50": round(float(report.summary["map50"]), 3),
            f"recall_s{int(SCORE * 100)}": round(float(report.summary["recall"]), 3),
            "false_per_picture": round(float(report.per_image["fp"].mean()), 3),
            "ap50": {c: round(float(v), 3) for c, v in per_class["ap50"].items()},
            "pictures": int(report.summary["n_images"])}


def _sheet(model, truth, data_root: Path, out: Path) -> Path:
    """The first 8 clutter scenes and 4 unknown-only photos with the model's detections."""
    from ml.evaluation import detections_sheet, predict

    images = [data_root / i for i in [*sorted(set(truth.loc[truth["split"] == "clutter", "image"]))[:8],
                                      *sorted(set(truth.loc[truth["split"] == "unknown", "image"]))[:4]]]
    return detections_sheet(images, predict(model, images), model.classes, out, SCORE)


def _training_summary(ws: Path) -> dict[str, Any]:
    """Steps and epochs of the base training (its last checkpoint's sidecar) and the wall
    seconds of ``train-base``; {} when absent."""
    sidecar = ws / ".objreg" / "runs" / "base-training" / "last.json"
    marker = ws / ".objreg" / "clutter-base-done"
    extra = json.loads(sidecar.read_text()).get("extra", {}) if sidecar.is_file() else {}
    wall = marker.read_text().split()[1] if marker.is_file() else None
    return {"steps": extra.get("step"), "epochs": extra.get("epoch"),
            "train_base_s": float(wall) if wall else None}


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| variant | clutter mAP50 | clutter recall @0.8, rule off / on | false det./scene @0.8 | "
             "known det./unknown-only picture @0.8, rule off / on | plain mAP50 (unseen instance) | "
             "per class in clutter | registration |", "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        c, p, u = r["clutter"], r["plain"], r["unknown"]
        per_class = ", ".join(f"{k} {v:.2f}" for k, v in c["ap50"].items())
        lines.append(f"| {r['variant']} | {c['map50']:.3f} | {c['recall_s80']:.3f} / "
                     f"{c['rule_on']['recall_s80']:.3f} | {c['false_per_picture']:.2f} | "
                     f"{u['known_per_picture']:.2f} / {u['rule_on']['known_per_picture']:.2f} | "
                     f"{p['map50']:.3f} | {per_class} | {_registration_text(r)} |")
    return "\n".join(lines)


def _registration_text(row: dict[str, Any]) -> str:
    reg = row.get("registration")
    if not reg:
        return "-"
    return (f"{reg['alias']}, {reg['steps']} steps, {reg['wall_s']:.0f} s"
            + ("" if reg["promoted"] else f" ({reg['gate']})"))


def main(argv: list[str] | None = None) -> dict[str, Any]:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("/tmp/objreg-clutter"))
    parser.add_argument("--variants", default=",".join(VARIANTS))
    parser.add_argument("--budget", type=float, default=300.0, help="train-base seconds of each base.")
    parser.add_argument("--scenes", type=int, default=120, help="clutter scenes judged on.")
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="A params override for every base (repeatable).")
    parser.add_argument("--learn", choices=CLASSES, metavar="CLASS",
                        help="Leave CLASS out of the bases, then register it from its captured "
                             "instance's plain views on each (`objreg learn`) and judge that too.")
    parser.add_argument("--learn-scene-p", default="0,0.5",
                        help="learn.scene_p values of those registrations (comma-separated).")
    parser.add_argument("--learn-budget", type=float, default=None,
                        help="objreg learn --time-budget (default: the product's).")
    parser.add_argument("--refit-rule", action="store_true",
                        help="Fit each base's unknown rule anew, as train-base now fits it.")
    parser.add_argument("--tag", default="")
    args = parser.parse_args(argv)
    variants = [v for v in args.variants.split(",") if v]
    unknown = [v for v in variants if v not in VARIANTS]
    if unknown:
        raise SystemExit(f"--variants: {', '.join(unknown)} not among {', '.join(VARIANTS)}")
    for needed in (ETH80 / "boxes.csv", GROCERY):
        if not needed.exists():
            raise SystemExit(f"{needed} is absent: the clutter benchmark needs ../shared/data")
    root = args.root.resolve()
    root.mkdir(parents=True, exist_ok=True)
    truth, data_root = clutter_set(root, args.scenes)
    rows = []
    result = RESULTS / f"clutter{'_' + args.tag if args.tag else ''}.json"
    for variant in variants:
        print(f"== {variant}", flush=True)
        classes = tuple(c for c in CLASSES if c != args.learn)
        ws = ensure_base(root, variant, args.budget, args.set, classes)
        figures = judge(ws, truth, data_root, args.refit_rule)
        rows.append({"variant": ws.name, "set": [*VARIANTS[variant][1], *args.set], **figures})
        print(table(rows[-1:]), flush=True)
        write_result(result, {"root": str(root), "budget": args.budget, "rows": rows})
        for scene_p in [float(v) for v in args.learn_scene_p.split(",") if v] if args.learn else []:
            registered = register(ws, args.learn, scene_p, args.learn_budget)
            rows.append(registration_row(registered, args.learn, scene_p, truth, data_root))
            print(table(rows[-1:]), flush=True)
            write_result(result, {"root": str(root), "budget": args.budget, "rows": rows})
    print("\n" + table(rows))
    print(f"wrote {result}")
    return {"rows": rows}


if __name__ == "__main__":
    main()
