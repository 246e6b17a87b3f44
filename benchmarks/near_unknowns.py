"""Near unknowns: objects a base never learned, some of which look like one it knows.

    python -m benchmarks.near_unknowns [--root DIR] [--eth80 apple,car,cow,cup,pear]
                                       [--sim pear,orange,plum,kiwi,ficus]
                                       [--base-budget 300] [--sim-base-budget 150]
                                       [--quantiles 0.01,0.001] [--tag NAME]

The bases are :mod:`benchmarks.first_try`'s (made the same way when absent, kept when
present under ``--root``):

- **ETH-80, leave one class out**: each class in turn is the unknown, shown to the base of the
  other four (instances 1-3 trained, 4 the test split): all 205 views of its five instances.
  A pear looks like an apple to a detector that never saw a pear; a car like nothing it knows.
- **The simulated cell** (apple, tomato, lime, lemon, banana): each ``--sim`` kind's capture
  session (60 views on the work area), kinds the base never saw (a kiwi beside apples, a plum
  beside tomatoes, an orange beside lemons).
- **Far unknowns**, on every base: the held-out fifth of ``../shared/data/grocery-packages``
  (173 shelf photos of cartons, hands and shelves; :func:`benchmarks.clutter.grocery_split`).

Per row: known-class detections at score >= 0.8 a picture with the base's unknown rule off
and on (``objreg detect --unknown drop``), the known class they name most, and the base's known
recall at 0.8 on its own test split with the rule off and on (what the rule costs). With
``--quantiles``, the same again for the rule fitted anew at each ``evaluate.unknown_quantile``
(the trade between near unknowns let through and known objects filed as unknown).

Prints the table; writes ``benchmarks/results/near_unknowns[_TAG].json``.
"""

from __future__ import annotations

import argparse
from collections import Counter
from pathlib import Path
from typing import Any

from benchmarks.common import ETH80, RESULTS, load_version, markdown_table, write_result

SCORE = 0.8


def known_detections(model, predictions, rule) -> dict[str, Any]:
    """Known-class detections at score >= :data:`SCORE` a picture in ``predictions``, with the
    unknown ``rule`` off and on, and how many of them each known class made (rule off)."""
    from ml.openset.rejection import unknown_mask

    off = on = 0
    named: Counter[str] = Counter()
    for p in predictions:
        sure = p["scores"] >= SCORE
        unknown = unknown_mask(p, rule)
        off += int(sure.sum())
        on += int((sure & ~unknown).sum())
        named.update(model.classes[int(label) - 1] for label in p["labels"][sure])
    n = max(1, len(predictions))
    return {"pictures": len(predictions), "known_per_picture": round(off / n, 3),
            "known_per_picture_rule_on": round(on / n, 3),
            "named_most": named.most_common(1)[0][0] if named else "-",
            "named": dict(named.most_common())}


def test_split(model, ws, params):
    """``(predictions, targets)`` of ``model`` on the workspace's test split."""
    import torch

    from ml.dataset.versioning import DataRepo
    from ml.engine.data import image_records
    from ml.evaluation import predict

    manifest = DataRepo(ws, params.workspace).manifest()
    records = image_records(manifest[manifest["split"] == "test"], model.classes)
    targets = [{"boxes": torch.as_tensor(r.boxes), "labels": torch.as_tensor(r.labels)} for r in records]
    return predict(model, [ws.data_dir / r.image for r in records]), targets


def known_recall(model, predictions, targets, rule, backend: str) -> dict[str, float]:
    """Recall at score >= :data:`SCORE` over ``predictions``, the unknown ``rule`` off and on."""
    from ml.evaluation import evaluate_predictions
    from ml.openset.rejection import unknown_mask

    kept = [{k: p[k][~unknown_mask(p, rule)] for k in ("boxes", "labels", "scores")} for p in predictions]
    out = {}
    for key, ps in (("recall", predictions), ("recall_rule_on", kept)):
        report = evaluate_predictions(ps, targets, model.classes, score_threshold=SCORE, backend=backend,
                                      ap50_95=False)
        out[key] = round(float(report.summary["recall"]), 3)
    return out


def rules_of(model, ws, params, quantiles: list[float]) -> dict[str, Any]:
    """The champion's own rule, and with ``quantiles`` the rule fitted again as base training
    fits it (one pass over its pictures) at each ``evaluate.unknown_quantile``."""
    from ml.dataset.versioning import DataRepo
    from ml.engine.runner import training_scenes
    from ml.openset.rejection import fit_rule, rule_fit_predictions

    rules = {"fitted": model.unknown_rejection}
    if not quantiles:
        return rules
    manifest = DataRepo(ws, params.workspace).manifest()
    scenes = training_scenes(manifest, model.classes, ws.data_dir, params.train)
    predictions, targets, fitted_on = rule_fit_predictions(model, manifest, ws.data_dir, params.evaluate,
                                                           group_transforms=scenes)
    for q in quantiles:
        evaluate = params.evaluate.model_copy(update={"unknown_quantile": q})
        rules[f"quantile {q:g}"] = fit_rule(predictions, targets, len(model.classes), fitted_on, evaluate)
    return rules


def eth80_views(label: str) -> list[Path]:
    from benchmarks.first_try import eth80_rows

    return [ETH80 / image for image in eth80_rows((label,), (1, 2, 3, 4, 5))["image"]]


def judge_base(ws: Path, base: str, unknowns: dict[str, list[Path]], far: list[Path],
               quantiles: list[float]) -> list[dict[str, Any]]:
    """One row per near unknown shown to the champion of ``ws`` and one for the far unknowns,
    for each of its rules (:func:`rules_of`)."""
    from ml.evaluation import predict

    model, w, params = load_version(ws)
    rules = rules_of(model, w, params, quantiles)
    test_predictions, targets = test_split(model, w, params)
    sets = [*unknowns.items(), ("grocery photos (far)", far)]
    shown = {kind: predict(model, paths, SCORE) for kind, paths in sets}
    rows = []
    for name, rule in rules.items():
        recall = known_recall(model, test_predictions, targets, rule, params.evaluate.backend)
        for kind, predictions in shown.items():
            rows.append({"base": base, "rule": name, "unknown": kind, "far": kind.endswith("(far)"),
                         **known_detections(model, predictions, rule), **recall})
            print(table(rows[-1:]), flush=True)
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    return markdown_table(
        ["base", "rule", "unknown shown", "pictures", "known det./picture @0.8: rule off / on",
         "named most", "known recall @0.8 on the base's test split: off / on"],
        ([r["base"], r["rule"], r["unknown"], r["pictures"],
          f"{r['known_per_picture']:.2f} / {r['known_per_picture_rule_on']:.2f}", r["named_most"],
          f"{r['recall']:.3f} / {r['recall_rule_on']:.3f}"] for r in rows))


def main(argv: list[str] | None = None) -> dict[str, Any]:
    from benchmarks.clutter import GROCERY, grocery_split
    from benchmarks.first_try import ETH80_CLASSES, SIM_CAPTURE_SEED, SIM_KINDS, _names, ensure_eth80_base
    from benchmarks.learn_object import capture, ensure_base

    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--root", type=Path, default=Path("/tmp/objreg-first-try"))
    parser.add_argument("--eth80", default=",".join(ETH80_CLASSES))
    parser.add_argument("--sim", default=",".join(SIM_KINDS))
    parser.add_argument("--base-budget", type=float, default=300.0)
    parser.add_argument("--sim-base-budget", type=float, default=150.0)
    parser.add_argument("--quantiles", default="",
                        help="Also fit each base's rule again at these evaluate.unknown_quantile "
                             "values (comma-separated) and judge each.")
    parser.add_argument("--tag", default="")
    args = parser.parse_args(argv)
    quantiles = [float(q) for q in args.quantiles.split(",") if q]
    eth80 = _names(args.eth80, ETH80_CLASSES, "--eth80")
    sim = _names(args.sim, SIM_KINDS, "--sim")
    for needed in (ETH80 / "boxes.csv", GROCERY):
        if not needed.exists():
            raise SystemExit(f"{needed} is absent: the near-unknown benchmark needs ../shared/data")
    root = args.root.resolve()
    far = grocery_split()[1]
    rows: list[dict[str, Any]] = []
    result = RESULTS / f"near_unknowns{'_' + args.tag if args.tag else ''}.json"
    for label in eth80:
        ws = root / f"eth80-no-{label}"
        ensure_eth80_base(ws, tuple(c for c in ETH80_CLASSES if c != label), args.base_budget)
        rows += judge_base(ws, f"ETH-80 without {label}", {f"{label} (5 instances)": eth80_views(label)}, far,
                           quantiles)
        write_result(result, {"root": str(root), "rows": rows})
    if sim:
        ws = root / "sim"
        ensure_base(ws, args.sim_base_budget)
        unknowns = {}
        for kind in sim:
            folder = capture(ws, kind, seed=SIM_CAPTURE_SEED)
            views = [sorted((folder / side).iterdir()) for side in ("front", "back")]
            unknowns[f"sim {kind}"] = [*views[0], *views[1]]
        rows += judge_base(ws, "sim (apple, tomato, lime, lemon, banana)", unknowns, far, quantiles)
        write_result(result, {"root": str(root), "rows": rows})
    print("\n" + table(rows))
    print(f"wrote {result}")
    return {"rows": rows}


if __name__ == "__main__":
    main()
