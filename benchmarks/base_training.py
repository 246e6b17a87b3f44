"""Time for base training to reach test mAP50 >= a target on the simulated cell.

    python -m benchmarks.base_training [--budget 900] [--probe-every 60] [--target 0.9]
                                       [--backbone mobilenet_v3_large_fpn] [--head conv]
                                       [--max-steps N] [--threads N] [--set train.lr=0.04 ...]

The seed dataset of the default params (5 fruit classes x 160 instances, 576x432, shadows) is
rendered into a temporary folder; a detector (the params' backbone weights) trains on its train split
under ``--budget`` seconds while a probe hook evaluates the held-out *test* scenes every
``--probe-every`` seconds of training, and once more at the end. Probe time is measured and
subtracted, so the reported training time is what training alone took. ``--max-steps`` fits the
schedule to a step count instead (to compare recipes at equal steps, e.g. two single-thread runs
side by side); ``--set`` overrides any ``model``/``train`` param. Prints a table; writes
``benchmarks/results/base_training_<backbone>_<head>[_<tag>].json``.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import yaml

from benchmarks.common import RESULTS, write_result
from ml.config import EvaluateParams, ModelParams, Params, with_overrides
from ml.dataset.classes import ClassRegistry
from ml.dataset.manifest import empty_manifest, read_manifest, write_manifest
from ml.dataset.schema import CLASSES_FILE, MANIFEST_FILE
from ml.detector.model import build_detector
from ml.engine.runner import train_detector
from ml.engine.trainer import HookBase
from ml.evaluation import evaluate
from ml.seed import seed_change


class TestProbe(HookBase):
    """Evaluates the test split every ``every_s`` seconds of training (probe time excluded)."""

    def __init__(self, manifest, data_root: Path, every_s: float, target: float) -> None:
        self.manifest, self.data_root = manifest, data_root
        self.every_s, self.target = every_s, target
        self.probe_s = 0.0
        self.records: list[dict] = []
        self._next = every_s

    def train_seconds(self) -> float:
        return self.trainer.elapsed_s() - self.probe_s

    def after_step(self) -> None:
        if self.train_seconds() >= self._next:
            self.probe()

    def after_train(self) -> None:
        if not self.records or self.records[-1]["step"] != self.trainer.step:
            self.probe()

    def probe(self) -> None:
        started = time.perf_counter()
        report = evaluate(self.trainer.model, self.manifest, self.data_root,
                          EvaluateParams(), split="test")
        self.trainer.model.train()
        took = time.perf_counter() - started
        self.probe_s += took
        self._next = self.train_seconds() + self.every_s
        record = {"train_s": round(self.train_seconds(), 1), "step": self.trainer.step,
                  "map50": round(report.summary["map50"], 4),
                  "map50_95": round(report.summary["map50_95"], 4),
                  "ms_per_image": round(report.summary["ms_per_image"], 1),
                  "per_class_ap50": dict(zip(report.per_class["class"],
                                             report.per_class["ap50"].round(4), strict=True))}
        self.records.append(record)
        print(f"  {record['train_s']:7.1f} s  step {record['step']:5d}  "
              f"mAP50 {record['map50']:.3f}  mAP50:95 {record['map50_95']:.3f}", flush=True)
        if record["map50"] >= self.target:
            self.trainer.request_stop("target reached")


def render_seed(folder: Path, params: Params) -> tuple[Path, object]:
    """The seed dataset of ``params`` rendered into ``folder/data``: (data root, manifest)."""
    data = folder / "data"
    (data / "images").mkdir(parents=True)
    ClassRegistry().save(data / CLASSES_FILE)
    write_manifest(empty_manifest(), data / MANIFEST_FILE)
    change = seed_change(folder / "staging", params.seed, params.sim)
    change.apply(data)
    return data, read_manifest(data / MANIFEST_FILE)


def main(argv: list[str] | None = None) -> dict:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--budget", type=float, default=900.0)
    parser.add_argument("--probe-every", type=float, default=60.0)
    parser.add_argument("--target", type=float, default=0.90)
    parser.add_argument("--backbone", default=None)
    parser.add_argument("--head", default=None)
    parser.add_argument("--max-steps", type=int, default=None)
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--set", action="append", default=[], metavar="SECTION.KEY=VALUE",
                        help="override a model/train param (YAML value), repeatable")
    parser.add_argument("--tag", default="", help="suffix of the JSON file name")
    args = parser.parse_args(argv)

    overrides: dict[str, dict] = {"model": {}, "train": {
        "time_budget_s": args.budget, "early_stop_patience": 1000, "max_steps": args.max_steps,
        "num_threads": args.threads}}
    for item in args.set:
        key, _, value = item.partition("=")
        section, _, name = key.partition(".")
        overrides.setdefault(section, {})[name] = yaml.safe_load(value)
    overrides["model"].update({k: v for k, v in (("backbone", args.backbone), ("head", args.head)) if v})
    if args.backbone:
        overrides["model"].setdefault("backbone_weights", ModelParams.weights_for(args.backbone))
    params = with_overrides(Params(), overrides)
    model_params, train = params.model, params.train
    with tempfile.TemporaryDirectory() as tmp:
        started = time.perf_counter()
        data, manifest = render_seed(Path(tmp), params)
        render_s = time.perf_counter() - started
        classes = list(params.seed.classes)
        print(f"seed: {manifest['image'].nunique()} images rendered in {render_s:.0f} s; "
              f"training {model_params.backbone}/{model_params.head} "
              f"(weights: {model_params.backbone_weights or 'random'}), "
              f"budget {args.budget:.0f} s, max steps {args.max_steps}, set {args.set}", flush=True)
        probe = TestProbe(manifest, data, args.probe_every, args.target)
        model = build_detector(classes, model_params)
        result = train_detector(model, manifest, data, train, out_dir=Path(tmp) / "run",
                                hooks=[probe], progress=False)
    reached = next((r for r in probe.records if r["map50"] >= args.target), None)
    best = max(probe.records, key=lambda r: r["map50"]) if probe.records else None
    summary = {
        "backbone": model_params.backbone, "head": model_params.head,
        "images": int(manifest["image"].nunique()), "classes": classes,
        "budget_s": args.budget, "max_steps": args.max_steps, "threads": args.threads,
        "overrides": args.set, "target_map50": args.target,
        "time_to_target_s": reached["train_s"] if reached else None,
        "best": best, "steps": result.steps, "images_per_s": round(result.images_per_s, 2),
        "stop_reason": result.stop_reason, "probes": probe.records,
    }
    tag = f"_{args.tag}" if args.tag else ""
    name = f"base_training_{model_params.backbone}_{model_params.head}{tag}.json"
    write_result(RESULTS / name, summary)
    print(f"\n| backbone | head | time to mAP50 >= {args.target} | best mAP50 (at s) | steps | img/s |")
    print("|---|---|---|---|---|---|")
    to_target = f"{reached['train_s']:.0f} s" if reached else f"not reached in {args.budget:.0f} s"
    best_txt = f"{best['map50']:.3f} ({best['train_s']:.0f} s)" if best else "-"
    print(f"| {model_params.backbone} | {model_params.head} | {to_target} | {best_txt} | "
          f"{result.steps} | {result.images_per_s:.1f} |")
    print(f"wrote {RESULTS / name}")
    return summary


if __name__ == "__main__":
    main()
