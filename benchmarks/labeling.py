"""Automatic labelling: the three labelers side by side (issue 4, paper Sect. 5).

    .venv/bin/python -m benchmarks.labeling [--quick] [--base-checkpoint PATH] [...]

Data:

* **sim**: simulated capture sessions (front + back, ``--views`` per side) of objects the base
  model never saw, under the default cell (lamp shadows, lamp gradient, sheen, exposure +-15 %,
  white balance), true boxes from the simulator.
* **sim-hard-shadows**: the same kinds under a low lamp (25-40 deg) with dark shadows
  (``shadow_strength`` 0.7): the case the paper's classical attempt failed on.
* **eth80**: the real ETH-80 views in ``../shared/data/eth80`` (boxes from the masks), only the
  held-out instances (the 4th and 5th of every category, sorted by name: apple4, apple5, car3,
  car5, ...); the first three train the eth80-tuned labeler.
  ETH-80 has no empty shot: the background labeler estimates the blue cloth row by row from the
  image margins (``ml.labeling.background.estimate_reference``); the classical labeler
  thresholds the Lab distance to the border's median colour.

Labelers: ``classical``, ``background`` (the default; on sim also ``background@0.25``, the same
with ``shadow_min_ratio`` 0.25, what a cell with darker shadows would set), ``learned``
(one-class Faster R-CNN from
the base checkpoint, RoI heads trained on the base scenes relabelled "object"; on eth80 also
``learned-eth80``, the same further trained on ETH-80 instances 1-3 (RoI heads only), and
``learned-eth80+rpn``, the same with the RPN trained too). Metrics per labeler and
source: mean IoU, share of images with IoU >= 0.8, CorLoc (IoU >= 0.5), each before (the best
raw candidate) and after post-processing (merge, slack, clip), the flagged share, the mean IoU
of the accepted images, and images/s on this machine (wall time, reading included).

The base checkpoint: ``--base-checkpoint`` or the cache (``benchmarks/results/cache/base``);
when neither exists a base detector is trained here first (``--base-budget`` seconds). Trained
labelers are cached too (delete the cache to retrain). Writes ``benchmarks/results/labeling.json``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from benchmarks.common import ETH80, RESULTS, write_result
from ml.config import LabelParams, ModelParams, SimParams, TrainParams
from ml.labeling import BackgroundLabeler, ClassicalLabeler, LabelResult, contact_sheet, iou
from ml.labeling.base import BaseLabeler

CACHE = RESULTS / "cache"
BASE_CLASSES = ["apple", "tomato", "lime", "lemon", "banana"]
NEW_KINDS = ["orange", "pear", "mug", "screwdriver"]  # never in the base data
HARD_SHADOWS = {"shadow_strength": 0.7, "light_elevation_min_deg": 25.0,
                "light_elevation_max_deg": 40.0}
ETH_TRAIN, ETH_TEST = (1, 2, 3), (4, 5)  # instance ranks within each category


# ---------------------------------------------------------------------------- data
def _manifest(gt: pd.DataFrame, val_every: int = 10) -> pd.DataFrame:
    """A minimal manifest (what ``ml.engine`` reads) from simulator ground truth."""
    m = pd.DataFrame({"image": gt["file"], "class_name": gt["class_name"], "role": "known",
                      "x1": gt["x1"], "y1": gt["y1"], "x2": gt["x2"], "y2": gt["y2"],
                      "split": "train"})
    files = sorted(m["image"].unique())
    m.loc[m["image"].isin(set(files[::val_every])), "split"] = "val"
    return m


def base_data(root: Path) -> pd.DataFrame:
    """Base scenes of the five base fruits (rendered once), as a manifest."""
    from ml.sim import render_base_scenes

    csv = root / "ground_truth.csv"
    if not csv.is_file():
        render_base_scenes(root, BASE_CLASSES, 100, SimParams(), seed=0)
    return _manifest(pd.read_csv(csv))


def base_checkpoint(path: str | None, budget_s: float) -> Path:
    """The base detector: ``path``, else the cache, else trained here for ``budget_s``."""
    if path:
        return Path(path)
    cached = CACHE / "base" / "ckpt" / "last.pt"
    if cached.is_file():
        return cached
    from ml.detector import build_detector
    from ml.engine import train_detector

    root = CACHE / "base"
    manifest = base_data(root)
    model = build_detector(BASE_CLASSES, ModelParams())
    print(f"training a base detector for {budget_s:.0f} s (no cached one) ...", flush=True)
    train_detector(model, manifest, root,
                   TrainParams(time_budget_s=budget_s, eval_every_s=max(60.0, budget_s / 3)),
                   out_dir=root / "ckpt")
    return cached


def sim_sessions(tag: str, sim: SimParams, views: int, kinds: Sequence[str]) -> list:
    """Capture sessions of ``kinds`` (cached under ``CACHE/sessions/<tag>``)."""
    from ml.sim import CaptureSession, capture_session

    out = []
    for i, kind in enumerate(kinds):
        root = CACHE / "sessions" / f"{tag}-{views}" / kind
        if (root / "ground_truth.csv").is_file():
            out.append(CaptureSession(root, kind, kind, views, root / "front", root / "back",
                                      root / "empty.png", root / "poses.csv",
                                      root / "ground_truth.csv"))
        else:
            out.append(capture_session(root, kind, sim, seed=1000 + i, views_per_side=views))
    return out


def _session_truth(session) -> dict[str, tuple[int, int, int, int]]:
    gt = session.ground_truth()
    return {str(session.root / f): (int(a), int(b), int(c), int(d))
            for f, a, b, c, d in zip(gt.file, gt.x1, gt.y1, gt.x2, gt.y2, strict=True)}


def eth80_frame() -> pd.DataFrame:
    """boxes.csv with ``rank``: the instance's place (1-5) among its category's, sorted."""
    frame = pd.read_csv(ETH80 / "boxes.csv")
    ranks = {inst: i + 1 for _, g in frame.groupby("category")
             for i, inst in enumerate(sorted(g["instance"].unique()))}
    frame["rank"] = frame["instance"].map(ranks)
    return frame


def eth80_manifest(frame: pd.DataFrame) -> pd.DataFrame:
    """ETH-80 training instances as a manifest (paths relative to the eth80 folder)."""
    return pd.DataFrame({"image": frame["image"], "class_name": frame["category"],
                         "role": "known", "x1": frame["xmin"], "y1": frame["ymin"],
                         "x2": frame["xmax"], "y2": frame["ymax"],
                         "split": "train"})


# ---------------------------------------------------------------------------- learned
def train_labeler(base: Path, manifest: pd.DataFrame, root: Path, out: Path, budget_s: float,
                  snapshots: Sequence[int], trainable: str = "roi_heads") -> dict[str, Any]:
    """Train (or reuse) a labeler; ``snapshots``: steps at which a copy is kept."""
    from ml.detector import save_checkpoint
    from ml.engine.trainer import HookBase
    from ml.labeling.learned import train_learned_labeler

    done = out / "labeler.json"
    if done.is_file():
        return json.loads(done.read_text())

    class Snapshots(HookBase):
        def after_step(self) -> None:
            if self.trainer.step in snapshots:
                save_checkpoint(self.trainer.model, out / f"step_{self.trainer.step}.pt")

    started = time.perf_counter()
    trained = train_learned_labeler(
        base, manifest, root,
        TrainParams(time_budget_s=budget_s, eval_every_s=1e9, checkpoint_every_s=120.0,
                    warmup_steps=10, lr=0.01, val_fraction=0.0),
        out, init="base", trainable=trainable, hooks=[Snapshots()])  # the paper's start
    info = {"checkpoint": str(out / "last.pt"), "steps": trained.result.steps,
            "seconds": round(time.perf_counter() - started, 1), "images": trained.images,
            "epochs": round(trained.result.epochs, 2), "trainable": trained.trainable,
            "snapshots": {str(s): str(out / f"step_{s}.pt") for s in snapshots
                          if (out / f"step_{s}.pt").is_file()}}
    done.write_text(json.dumps(info, indent=2))
    return info


# ---------------------------------------------------------------------------- scoring
def score(results: list[LabelResult], truth: dict, seconds: float) -> dict[str, Any]:
    after = np.array([iou(r.box, truth[str(r.image)]) for r in results])
    before = np.array([iou(r.raw_box, truth[str(r.image)]) for r in results])
    flagged = np.array([bool(r.flags) for r in results])
    return {
        "n": len(results),
        "mean_iou": float(after.mean()), "share_iou_0.8": float((after >= 0.8).mean()),
        "corloc": float((after >= 0.5).mean()),
        "raw_mean_iou": float(before.mean()), "raw_share_iou_0.8": float((before >= 0.8).mean()),
        "raw_corloc": float((before >= 0.5).mean()),
        "flagged": float(flagged.mean()),
        "accepted_mean_iou": float(after[~flagged].mean()) if (~flagged).any() else float("nan"),
        "images_per_s": len(results) / max(seconds, 1e-9),
    }


def run_sessions(labeler: BaseLabeler, sessions, use_reference: bool = True):
    results, truth, seconds = [], {}, 0.0
    for s in sessions:
        t = time.perf_counter()
        results += labeler.label(s.images(), s.empty_image if use_reference else None)
        seconds += time.perf_counter() - t
        truth.update(_session_truth(s))
    return results, truth, seconds


def run_eth80(labeler: BaseLabeler, frame: pd.DataFrame):
    results, truth, seconds = [], {}, 0.0
    for _, views in frame.groupby("instance", sort=True):  # one instance = one session
        paths = [ETH80 / f for f in views["image"]]
        t = time.perf_counter()
        results += labeler.label(paths, None)
        seconds += time.perf_counter() - t
        for p, row in zip(paths, views.itertuples(), strict=True):
            truth[str(p)] = (row.xmin, row.ymin, row.xmax, row.ymax)
    return results, truth, seconds


def suspect_truth(per: dict[str, list[LabelResult]], truth: dict) -> int:
    """Views where the classical and background labelers agree (IoU >= 0.9 with each other)
    but both miss the mask box (IoU < 0.8): most likely a mask that does not fit its image."""
    a = {str(r.image): r.box for r in per["classical"]}
    count = 0
    for r in per["background"]:
        k = str(r.image)
        if iou(r.box, a[k]) >= 0.9 and iou(r.box, truth[k]) < 0.8 and iou(a[k], truth[k]) < 0.8:
            count += 1
    return count


# ---------------------------------------------------------------------------- report
COLUMNS = [("mean_iou", "IoU"), ("share_iou_0.8", ">=.8"), ("corloc", "CorLoc"),
           ("raw_mean_iou", "raw IoU"), ("raw_share_iou_0.8", "raw>=.8"),
           ("raw_corloc", "rawCorLoc"), ("flagged", "flagged"),
           ("accepted_mean_iou", "IoU ok"), ("images_per_s", "img/s")]


def table(rows: list[dict[str, Any]]) -> str:
    head = f"| {'data':17s} | {'labeler':17s} | {'n':>4s} | " + " | ".join(
        f"{name:>9s}" for _, name in COLUMNS) + " |"
    lines = [head, "|" + "|".join("-" * (len(c) + 0) for c in head.split("|")[1:-1]) + "|"]
    for r in rows:
        cells = []
        for key, _ in COLUMNS:
            v = r[key]
            cells.append(f"{v:9.1f}" if key == "images_per_s" else f"{v:9.3f}")
        lines.append(f"| {r['data']:17s} | {r['labeler']:17s} | {r['n']:4d} | "
                     + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    global CACHE
    ap = argparse.ArgumentParser(prog="python -m benchmarks.labeling", description=__doc__,
                                 formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--views", type=int, default=30, help="views per side (default 30: 60)")
    ap.add_argument("--kinds", default=",".join(NEW_KINDS))
    ap.add_argument("--base-checkpoint", default=None)
    ap.add_argument("--base-budget", type=float, default=1800.0)
    ap.add_argument("--labeler-budget", type=float, default=600.0)
    ap.add_argument("--eth-budget", type=float, default=600.0)
    ap.add_argument("--snapshots", default="25,75")
    ap.add_argument("--eth-every", type=int, default=1, help="every k-th ETH-80 view only")
    ap.add_argument("--no-learned", action="store_true", help="classical + background only")
    ap.add_argument("--quick", action="store_true", help="5 views a side, 2 kinds, no learned")
    ap.add_argument("--out", default=str(RESULTS / "labeling.json"))
    ap.add_argument("--cache", default=str(CACHE), help="sessions, base model, labelers")
    args = ap.parse_args(argv)
    CACHE = Path(args.cache)
    if args.quick:
        args.views, args.kinds, args.no_learned = 5, "orange,mug", True
    kinds = [k for k in args.kinds.split(",") if k]
    snapshots = [int(s) for s in args.snapshots.split(",") if s]
    params = LabelParams()
    started = time.perf_counter()
    rows: list[dict[str, Any]] = []
    report: dict[str, Any] = {
        "machine": {"platform": platform.platform(), "cpus": os.cpu_count(),
                    "load_avg_start": list(os.getloadavg())},
        "label_params": params.model_dump(), "kinds": kinds, "views_per_session": 2 * args.views,
    }
    sheets = Path(args.out).parent / "labeling_sheets"
    sheets.mkdir(parents=True, exist_ok=True)

    learned = None
    if not args.no_learned:
        base = base_checkpoint(args.base_checkpoint, args.base_budget)
        base_root = CACHE / "base"
        info = train_labeler(base, base_data(base_root).assign(split="train"), base_root,
                             CACHE / "labeler-sim",
                             args.labeler_budget, snapshots)
        report["learned_training"] = {"base_checkpoint": str(base), **info}
        from ml.detector import read_sidecar

        report["base_model"] = {"checkpoint": str(base), "extra": read_sidecar(base).get("extra")}
        from ml.labeling.learned import LearnedLabeler

        learned = LearnedLabeler(params, checkpoint=info["checkpoint"])

    def labelers(sim_variant: bool = False):
        yield "classical", ClassicalLabeler(params)
        yield "background", BackgroundLabeler(params)
        if sim_variant:  # a cell with darker shadows would set a lower shadow floor
            low = params.model_copy(update={"shadow_min_ratio": 0.25})
            yield "background@0.25", BackgroundLabeler(low)
        if learned is not None:
            yield "learned", learned

    for tag, sim in (("sim", SimParams()), ("sim-hard-shadows", SimParams(**HARD_SHADOWS))):
        sessions = sim_sessions(tag, sim, args.views, kinds)
        for name, labeler in labelers(sim_variant=True):
            results, truth, seconds = run_sessions(labeler, sessions)
            row = {"data": tag, "labeler": name, **score(results, truth, seconds)}
            rows.append(row)
            print(table([row]).splitlines()[-1], flush=True)
            contact_sheet(results[: 2 * args.views], sheets / f"{tag}_{name}.jpg", columns=10,
                          thumb=128, truth=truth, title=f"{tag} {kinds[0]}: {name}")
        if learned is not None and tag == "sim":  # does more labeler training help?
            from ml.labeling.learned import LearnedLabeler

            # every 3rd view of each session, for every snapshot and the final labeler
            curve = []
            points = [*sorted(((int(s), p) for s, p in info["snapshots"].items())),
                      (info["steps"], info["checkpoint"])]
            for step, path in points:
                lab = LearnedLabeler(params, path)
                results, truth, seconds = [], {}, 0.0
                for s in sessions:
                    t0 = time.perf_counter()
                    results += lab.label(s.images()[::3])
                    seconds += time.perf_counter() - t0
                    truth.update(_session_truth(s))
                curve.append({"step": step, **score(results, truth, seconds)})
                print(f"learned after {step} steps: mean IoU {curve[-1]['mean_iou']:.3f}",
                      flush=True)
            report["learned_training_curve"] = curve

    if ETH80.is_dir():
        frame = eth80_frame()
        test = frame[frame["rank"].isin(ETH_TEST)].iloc[:: max(1, args.eth_every)]
        per: dict[str, list[LabelResult]] = {}
        eth_labelers = list(labelers())
        if learned is not None:
            info_eth = train_labeler(Path(info["checkpoint"]),
                                     eth80_manifest(frame[frame["rank"].isin(ETH_TRAIN)]),
                                     ETH80, CACHE / "labeler-eth80", args.eth_budget, [])
            report["learned_eth80_training"] = info_eth
            from ml.labeling.learned import LearnedLabeler

            eth_labelers.append(("learned-eth80", LearnedLabeler(params, info_eth["checkpoint"])))
            # The base RPN never saw objects this big on cloth: train it too ("heads").
            info_rpn = train_labeler(Path(info["checkpoint"]),
                                     eth80_manifest(frame[frame["rank"].isin(ETH_TRAIN)]),
                                     ETH80, CACHE / "labeler-eth80-heads", args.eth_budget, [],
                                     trainable="heads")
            report["learned_eth80_heads_training"] = info_rpn
            eth_labelers.append(("learned-eth80+rpn", LearnedLabeler(params, info_rpn["checkpoint"])))
        for name, labeler in eth_labelers:
            results, truth, seconds = run_eth80(labeler, test)
            per[name] = results
            row = {"data": "eth80 held-out", "labeler": name, **score(results, truth, seconds)}
            rows.append(row)
            print(table([row]).splitlines()[-1], flush=True)
            contact_sheet(results[:41], sheets / f"eth80_{name}.jpg", columns=9, thumb=128,
                          truth=truth, title=f"eth80 {test['instance'].iloc[0]}: {name}")
        report["eth80_suspect_masks"] = suspect_truth(per, truth)
    else:
        report["eth80"] = f"skipped: {ETH80} is absent"

    report["rows"] = rows
    report["seconds"] = round(time.perf_counter() - started, 1)
    report["machine"]["load_avg_end"] = list(os.getloadavg())
    text = table(rows)
    print("\n" + text)
    out = write_result(Path(args.out), report)
    (out.with_suffix(".md")).write_text(text + "\n")
    print(f"\nwrote {out} (and {out.with_suffix('.md').name}); contact sheets in {sheets}")
    return report


if __name__ == "__main__":
    main()
