"""The learned labeler trained the way the detector is: a one-class ("object") detector from the
ImageNet-pretrained body with the default ``params.yaml`` recipe, on views like the captures.

    python -m benchmarks.learned_labeler [--data eth80,sim] [--train-s 150]
                                         [--sim-train mixed|default|base] [--train-views 10]
                                         [--train-size 256] [--sizes 256,352] [--thresholds 0.3,0.6]

``benchmarks.labeling``'s learned labelers (``label.learned_init: base``) start from the simulated
cell's base detector and train its RoI heads on base *scenes* (small objects) relabelled
"object"; on unseen ETH-80 instances they reached 0.43-0.55 mean IoU. Here the product's
``train_learned_labeler`` starts fresh (``label.learned_init: fresh``, the default): the whole
default recipe trains (the body's top stages, FPN, RPN and heads) from the ImageNet body, on
close-up views:

* **eth80**: ETH-80 instances 1-3 of every category relabelled "object"; judged on instances 4
  and 5 (``benchmarks.labeling``'s split);
* **sim**: simulated capture sessions (10 views a side) of the sim's kinds other than the four
  judged ones (orange, pear, mug, screwdriver); ``--sim-train default`` renders them all under
  the default lamp, ``mixed`` every second kind under the low lamp with hard shadows; ``base``
  trains on the base scenes instead (what base training in a new sim workspace has). Judged on
  the four kinds' sessions (30 views a side) under the default cell and hard shadows.

Each labeler is scored as ``benchmarks.labeling`` scores (mean IoU after the labeler's merge and
of its best raw box, CorLoc, images/s) beside the default ``background`` labeler on the same
pictures; ``--sizes`` and ``--thresholds`` score the learned labelers at other inference sizes
and score thresholds too. Models are cached in ``benchmarks/results/cache/learned-labeler/``.
Prints a table and writes ``benchmarks/results/learned_labeler.json``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path
from typing import Any

import pandas as pd
import torch

from benchmarks.common import RESULTS, write_result
from benchmarks.labeling import CACHE as LABELING_CACHE
from benchmarks.labeling import (
    ETH80,
    ETH_TEST,
    ETH_TRAIN,
    HARD_SHADOWS,
    NEW_KINDS,
    base_data,
    eth80_frame,
    eth80_manifest,
    run_eth80,
    run_sessions,
    score,
    sim_sessions,
)
from ml.config import Params, SimParams, load_params, with_overrides
from ml.detector import build_detector
from ml.labeling import BackgroundLabeler
from ml.labeling.learned import OBJECT, LearnedLabeler, relabel_as_object, train_learned_labeler
from ml.sim import KNOWN_KINDS, UNKNOWN_KINDS

REPO = Path(__file__).resolve().parents[1]
CACHE = RESULTS / "cache" / "learned-labeler"


def _train(name: str, manifest: pd.DataFrame, root: Path, params: Params, train_s: float) -> tuple[Path, int]:
    """A one-class detector trained ``train_s`` seconds on ``manifest`` (cached by name)."""
    out = CACHE / f"{name}-{train_s:g}s"
    steps_file = out / "steps.txt"
    if not (out / "last.pt").is_file() or not steps_file.is_file():
        print(f"{name}: training a one-class detector for {train_s:g} s on {manifest['image'].nunique()} "
              "views", flush=True)
        train = with_overrides(params, {"train": {"time_budget_s": train_s, "early_stop_patience": 1000,
                                                  "eval_every_s": 1e9, "val_fraction": 0.0}}).train
        # the product's labeler training from a fresh start (a base of the default architecture)
        trained = train_learned_labeler(build_detector([OBJECT], params.model), manifest, root, train,
                                        out, init="fresh", progress=False)
        steps_file.write_text(str(trained.result.steps))
    return out / "last.pt", int(steps_file.read_text())


def _sim_training(mode: str, views: int) -> pd.DataFrame:
    if mode == "base":  # what a sim workspace's base training trains it on: the base scenes
        root = LABELING_CACHE / "base"
        scenes = relabel_as_object(base_data(root))
        return scenes.assign(image=[str(root / f) for f in scenes["image"]], split="train")
    kinds = [k for k in KNOWN_KINDS + UNKNOWN_KINDS if k not in NEW_KINDS]
    if mode == "default":
        sessions = sim_sessions("labeler-train-many", SimParams(), views, kinds)
    else:
        sessions = (sim_sessions("labeler-train-many", SimParams(), views, kinds[::2])
                    + sim_sessions("labeler-train-hard", SimParams(**HARD_SHADOWS), views, kinds[1::2]))
    rows = []
    for session in sessions:
        gt = session.ground_truth()
        rows += [{"image": str(session.root / f), "class_name": OBJECT, "role": "known", "x1": a, "y1": b,
                  "x2": c, "y2": d, "split": "train"}
                 for f, a, b, c, d in zip(gt.file, gt.x1, gt.y1, gt.x2, gt.y2, strict=True)]
    return pd.DataFrame(rows)


def _learned(name: str, checkpoint: Path, args: argparse.Namespace, params: Params):
    """(row name, labeler) for each inference size x score threshold asked for; the trained size
    and the params' threshold keep the plain name."""
    for size in args.sizes or [params.model.min_size]:
        for thresh in args.thresholds or [params.label.learned_score_thresh]:
            labeler = LearnedLabeler(params.label.model_copy(update={"learned_score_thresh": thresh}),
                                     checkpoint)
            labeler.model.transform.min_size = (size,)
            labeler.model.transform.max_size = round(size * params.model.max_size / params.model.min_size)
            tags = [f"{size} px"] * (size != params.model.min_size)
            tags += [f"score >= {thresh:g}"] * (thresh != params.label.learned_score_thresh)
            yield (f"{name}, {', '.join(tags)}" if tags else name), labeler


def _row(data: str, labeler: str, scored: dict[str, Any], **extra) -> dict[str, Any]:
    return {"data": data, "labeler": labeler, **{k: round(v, 4) for k, v in scored.items()}, **extra}


def run(args: argparse.Namespace) -> list[dict[str, Any]]:
    params = load_params(REPO / "params.yaml")
    if args.train_size:  # the labelers train (and by default label) at this short side
        params = with_overrides(params, {"model": {
            "min_size": args.train_size,
            "max_size": round(args.train_size * params.model.max_size / params.model.min_size)}})
    label = params.label
    size_tag = f"-{args.train_size}px" if args.train_size else ""
    rows = []
    if "eth80" in args.data:
        frame = eth80_frame()
        train = relabel_as_object(eth80_manifest(frame[frame["rank"].isin(ETH_TRAIN)]))
        checkpoint, steps = _train(f"eth80{size_tag}", train, ETH80, params, args.train_s)
        test = frame[frame["rank"].isin(ETH_TEST)]
        for name, labeler in (*_learned("learned (ImageNet body, ETH-80 1-3)", checkpoint, args, params),
                              ("background", BackgroundLabeler(label))):
            rows.append(_row("eth80 held-out", name, score(*run_eth80(labeler, test)),
                             steps=steps if "learned" in name else None))
            print(rows[-1], flush=True)
    if "sim" in args.data:
        views_tag = f"-{args.train_views}views" if args.train_views != 10 else ""
        checkpoint, steps = _train(f"sim-{args.sim_train}{views_tag}{size_tag}",
                                   _sim_training(args.sim_train, args.train_views), Path("/"),
                                   params, args.train_s)
        for tag, sim in (("sim", SimParams()), ("sim-hard-shadows", SimParams(**HARD_SHADOWS))):
            sessions = sim_sessions(tag, sim, 30, NEW_KINDS)
            learned = ("learned (ImageNet body, the base scenes)" if args.sim_train == "base" else
                       f"learned (ImageNet body, the other 28 kinds, {args.sim_train} lamp)")
            for name, labeler in (*_learned(learned, checkpoint, args, params),
                                  ("background", BackgroundLabeler(label))):
                rows.append(_row(tag, name, score(*run_sessions(labeler, sessions)),
                                 steps=steps if "learned" in name else None))
                print(rows[-1], flush=True)
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| data | labeler | steps | n | mean IoU | IoU >= 0.8 | CorLoc | raw IoU | img/s |",
             "|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['data']} | {r['labeler']} | {r['steps'] or ''} | {r['n']} | "
                     f"{r['mean_iou']:.3f} | {r['share_iou_0.8']:.3f} | {r['corloc']:.3f} | "
                     f"{r['raw_mean_iou']:.3f} | {r['images_per_s']:.0f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.learned_labeler", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", default="eth80,sim")
    ap.add_argument("--train-s", type=float, default=150.0, help="training seconds of each labeler")
    ap.add_argument("--sim-train", choices=["default", "mixed", "base"], default="mixed",
                    help="base: the sim base scenes (about 200, 100 boxes of each of the five "
                         "base fruits), as a new workspace's base training has them")
    ap.add_argument("--train-size", type=int, default=None,
                    help="the labelers' training short side (default: model.min_size)")
    ap.add_argument("--train-views", type=int, default=10,
                    help="views a side of each simulated training kind's session")
    ap.add_argument("--sizes", type=lambda v: [int(x) for x in v.split(",")], default=None,
                    help="the learned labelers' inference short sides, e.g. 256,352 (default: "
                         "model.min_size, which they train at)")
    ap.add_argument("--thresholds", type=lambda v: [float(x) for x in v.split(",")], default=None,
                    help="their score thresholds, e.g. 0.3,0.6 (default: label.learned_score_thresh)")
    args = ap.parse_args(argv)
    torch.set_num_threads(2)
    started = time.perf_counter()
    rows = run(args)
    report = {"args": vars(args), "rows": rows, "table": table(rows),
              "seconds": round(time.perf_counter() - started, 1)}
    write_result(RESULTS / "learned_labeler.json", report, indent=1)
    print(report["table"])
    return report


if __name__ == "__main__":
    main()
