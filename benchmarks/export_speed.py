"""FPGA export of the default detector: latency and accuracy of torch eager against the edge
runtime in ONNX FP32 and INT8.

    python -m benchmarks.export_speed [--train-s 150] [--fold 5] [--images 0] [--calibration 32]
                                      [--threads 2] [--method percentile] [--fine-tune-steps N]
                                      [--compare-plain] [--retrain]

Two detectors with the default ``params.yaml`` (since 2026-12-18 the ImageNet-pretrained
EfficientNet-Lite0 body) are trained for ``--train-s`` seconds each and kept in
``benchmarks/results/cache/export/<data>/`` (reused while the params and the budget are the
same; ``--retrain`` trains anew):

* **sim**: on the default seed's train scenes; judged on its test scenes;
* **eth80**: on ETH-80 instance fold ``--fold`` (four instances of apple, car, cow, cup and pear;
  ``benchmarks.real_folds``), judged on the fifth instance's views, which no model saw.

Each is exported (``ml.export.export_bundle``, INT8 calibrated on ``--calibration`` training
images, its INT8 parts from the quantization-aware fine-tune of ``export.int8_fine_tune_steps``
or ``--fine-tune-steps``). ``--compare-plain`` also exports without the fine-tune and adds its
INT8 row, in the same run. Per image: wall time of torch eager and of the edge runtime
(preprocess, DPU parts in onnxruntime, numpy CPU part, whose share of the wall time is shown),
one image at a time, median over the images; also the process CPU time (all threads), which a
loaded machine disturbs less. Accuracy: mAP50 and per-class AP50
(``ml.evaluation.evaluate_predictions``) of each runtime, the FP32 edge runtime's match to torch
(same label, IoU >= 0.99, score within 1e-3), and how often each edge runtime takes torch's
unknown-object decision (under the rule that base training would fit, ``evaluate.unknown_rule``;
the same detection paired by label and IoU >= 0.5; those at the operating score
``evaluate.score_threshold``; ``ml.export.verify.unknown_agreement``). Prints a
table, writes ``benchmarks/results/export_speed.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import hashlib
import json
import shutil
import statistics
import time
from pathlib import Path
from typing import Any

import torch

from benchmarks.base_training import render_seed
from benchmarks.common import RESULTS, write_result
from benchmarks.real_folds import CATEGORIES, ETH80, fold_manifest
from ml.config import ExportParams, Params, load_params, with_overrides
from ml.dataset.manifest import read_manifest
from ml.detector.checkpoint import load_checkpoint
from ml.detector.model import Detector, build_detector
from ml.edge import EdgeDetector, read_rgb
from ml.engine.data import image_records
from ml.engine.runner import train_detector
from ml.evaluation import evaluate_predictions, predict
from ml.export import export_bundle
from ml.export.calibration import calibration_images, torch_detections
from ml.export.verify import match_report, unknown_agreement
from ml.openset.rejection import edge_prediction, fit_unknown_rejection, unknown_mask
from ml.sampling import evenly_spaced

REPO = Path(__file__).resolve().parents[1]
CACHE = RESULTS / "cache" / "export"


def _trained(name: str, classes: list[str], manifest, data_root: Path, params: Params,
             train_s: float, retrain: bool) -> Detector:
    """The default detector trained on ``manifest``'s train split for ``train_s`` seconds, from
    the cache when one was trained with the same params, data and budget."""
    folder = CACHE / name
    key = hashlib.sha256(json.dumps([params.model.model_dump(mode="json"),
                                     params.train.model_dump(mode="json"), classes, train_s,
                                     sorted(manifest["image"].unique())]).encode()).hexdigest()
    checkpoint = folder / "run" / "last.pt"
    if not retrain and checkpoint.is_file() and (folder / "key.txt").is_file() \
            and (folder / "key.txt").read_text() == key:
        print(f"{name}: the cached model ({checkpoint})", flush=True)
        return load_checkpoint(checkpoint)
    print(f"{name}: training the default detector for {train_s:.0f} s", flush=True)
    train = with_overrides(params, {"train": {"time_budget_s": train_s, "early_stop_patience": 1000,
                                              "eval_every_s": train_s * 10}}).train
    shutil.rmtree(folder, ignore_errors=True)
    model = build_detector(classes, params.model)
    train_detector(model, manifest, data_root, train, out_dir=folder / "run", progress=False)
    (folder / "key.txt").write_text(key)
    return load_checkpoint(checkpoint)


def _source(name: str, manifest, data_root: Path, classes: list[str], params: Params,
            args: argparse.Namespace) -> dict[str, Any]:
    """A trained model, its test images and boxes, and its calibration images."""
    model = _trained(name, classes, manifest, data_root, params, args.train_s, args.retrain)
    # the unknown-object rule as base training fits it, exported in the manifest
    model.unknown_rejection = fit_unknown_rejection(model, manifest, data_root, params.evaluate)
    records = image_records(manifest[manifest["split"] == "test"], classes)
    records = evenly_spaced(records, args.images) if args.images > 0 else records
    return {"model": model, "files": [data_root / r.image for r in records],
            "targets": [{"boxes": torch.from_numpy(r.boxes), "labels": torch.from_numpy(r.labels)}
                        for r in records],
            "calibration": calibration_images(manifest, data_root, args.calibration)}


def sim_source(params: Params, args: argparse.Namespace) -> dict[str, Any]:
    """The default seed (rendered once into the cache): train scenes to train, test to judge."""
    folder = CACHE / "sim-seed"
    if not (folder / "data" / "manifest.csv").is_file():
        shutil.rmtree(folder, ignore_errors=True)
        print("sim: rendering the default seed", flush=True)
        render_seed(folder, params)
    data = folder / "data"
    return _source("sim", read_manifest(data / "manifest.csv"), data, list(params.seed.classes),
                   params, args)


def eth80_source(params: Params, args: argparse.Namespace) -> dict[str, Any] | None:
    """ETH-80 instance fold ``args.fold``: four instances to train, the fifth to judge."""
    if not (ETH80 / "boxes.csv").is_file():
        return None
    return _source("eth80", fold_manifest(args.fold), ETH80, list(CATEGORIES), params, args)


def _time_torch(model, images) -> tuple[list, list[float], list[float]]:
    """Detections, wall seconds and process CPU seconds (all threads) per image."""
    dets, secs, proc = [], [], []
    for im in images:
        t0, c0 = time.perf_counter(), time.process_time()
        dets += torch_detections(model, [im])
        secs.append(time.perf_counter() - t0)
        proc.append(time.process_time() - c0)
    return dets, secs, proc


def _time_edge(edge: EdgeDetector, images) -> tuple[list, list[float], list[float], list[float]]:
    """Detections, wall seconds, the CPU part's seconds, process CPU seconds per image."""
    dets, secs, cpu, proc = [], [], [], []
    for im in images:
        t0, c0 = time.perf_counter(), time.process_time()
        d = edge.detect(im)
        secs.append(time.perf_counter() - t0)
        proc.append(time.process_time() - c0)
        cpu.append(d.cpu_s)
        dets.append(d)
    return dets, secs, cpu, proc


def _scores(dets, targets, classes) -> dict[str, Any]:
    """mAP50 and per-class AP50 of ``(boxes, labels, scores)`` triples against ``targets``."""
    preds = [{"boxes": torch.from_numpy(b), "labels": torch.from_numpy(lab), "scores": torch.from_numpy(s)}
             for b, lab, s in dets]
    report = evaluate_predictions(preds, targets, classes, backend="pycocotools")
    return {"map50": float(report.summary["map50"]),
            "per_class_ap50": dict(zip(report.per_class["class"], report.per_class["ap50"].round(4),
                                       strict=True))}


def _export(model, out: Path, params: ExportParams, calibration, name: str) -> tuple[dict, float]:
    t0 = time.perf_counter()
    manifest = export_bundle(model, out, params, calibration, data_version=None,
                             model_info={"benchmark": name})
    return manifest, time.perf_counter() - t0


def run_one(name: str, data: dict[str, Any], out: Path, params: ExportParams, threads: int,
            score_threshold: float, compare_plain: bool = False) -> list[dict]:
    """Export ``data``'s model into ``out``; time and score torch, FP32 and INT8 on its images
    (``compare_plain``: also the INT8 parts of an export without the fine-tune, in ``out``-plain)."""
    model = data["model"]
    manifest, export_s = _export(model, out, params, data["calibration"], name)
    runtimes = [("fp32", out, "ONNX FP32"), ("int8", out, "ONNX INT8")]
    if compare_plain and params.int8_fine_tune_steps:
        plain = out.with_name(out.name + "-plain")
        untuned = params.model_copy(update={"int8_fine_tune_steps": 0})
        _export(model, plain, untuned, data["calibration"], name)
        runtimes.append(("int8", plain, "ONNX INT8, no fine-tune"))
    images = [read_rgb(p) for p in data["files"]]
    ref, torch_s, torch_proc = _time_torch(model, images)
    rule = model.unknown_rejection
    with_norms = predict(model, images, batch_size=1)  # the same detections, with their features
    rows = [{"data": name, "runtime": "torch eager", "ms": 1000 * statistics.median(torch_s),
             "cpu_ms": 1000 * statistics.median(torch_proc), "cpu_share": None, "match": None,
             "unknown": None, **_scores(ref, data["targets"], model.classes)}]
    for precision, bundle, label in runtimes:
        edge = EdgeDetector(bundle, precision, threads=threads)
        edge.detect(images[0])  # warm-up (session allocation)
        found, secs, cpu, proc = _time_edge(edge, images)
        dets = [(d.boxes, d.labels, d.scores) for d in found]
        match = match_report(ref, dets) if precision == "fp32" else None
        unknown = rule and unknown_agreement(
            [(p["boxes"].numpy(), p["labels"].numpy(), p["scores"].numpy()) for p in with_norms],
            [unknown_mask(p, rule).numpy() for p in with_norms], dets,
            [unknown_mask(edge_prediction(d), rule).numpy() for d in found], min_score=score_threshold)
        rows.append({"data": name, "runtime": label,
                     "ms": 1000 * statistics.median(secs), "cpu_ms": 1000 * statistics.median(proc),
                     "cpu_share": statistics.median(c / s for c, s in zip(cpu, secs, strict=True)),
                     "match": match and {k: match[k] for k in ("matched", "n_reference", "n_candidate",
                                                               "min_iou", "max_score_diff")},
                     "unknown": unknown, **_scores(dets, data["targets"], model.classes)})
    for row in rows:
        row.update(images=len(images), export_s=round(export_s, 1), dpu_check=manifest["dpu_report"],
                   input=[manifest["input"]["height"], manifest["input"]["width"]],
                   calibration=manifest["quantization"]["calibration_method"],
                   fine_tune=manifest["quantization"]["fine_tune"])
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| data | runtime | wall ms/image | vs torch | CPU-time ms/image | vs torch | CPU-part share "
             "| mAP50 | vs torch, points | worst class change | FP32 match | unknown decisions as torch |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|"]
    torch_rows = {r["data"]: r for r in rows if r["runtime"] == "torch eager"}
    for r in rows:
        base = torch_rows[r["data"]]
        share = "" if r["cpu_share"] is None else f"{100 * r['cpu_share']:.0f} %"
        match = "" if not r["match"] else f"{r['match']['matched']}/{r['match']['n_reference']}"
        unknown = "" if not r.get("unknown") else (
            f"{r['unknown']['agree']}/{r['unknown']['n_reference']} "
            f"({r['unknown']['reference_unknown']} vs {r['unknown']['candidate_unknown']} unknown)")
        change = {c: 100 * (ap - base["per_class_ap50"][c]) for c, ap in r["per_class_ap50"].items()}
        worst = min(change, key=change.get)
        lines.append(f"| {r['data']} | {r['runtime']} | {r['ms']:.0f} | {base['ms'] / r['ms']:.2f}x | "
                     f"{r['cpu_ms']:.0f} | {base['cpu_ms'] / r['cpu_ms']:.2f}x | {share} | "
                     f"{r['map50']:.3f} | {100 * (r['map50'] - base['map50']):+.1f} | "
                     f"{worst} {change[worst]:+.1f} | {match} | {unknown} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--train-s", type=float, default=150.0, help="training seconds of each model")
    ap.add_argument("--fold", type=int, default=5, choices=range(1, 6), help="ETH-80 instance fold")
    ap.add_argument("--images", type=int, default=0, help="test images per data source (0: all)")
    ap.add_argument("--calibration", type=int, default=ExportParams().calibration_images,
                    help="INT8 calibration images")
    ap.add_argument("--threads", type=int, default=2, help="torch and onnxruntime threads")
    ap.add_argument("--method", default=ExportParams().calibration_method,
                    choices=["minmax", "percentile", "entropy"], help="INT8 calibration before pow2 rounding")
    ap.add_argument("--fine-tune-steps", type=int, default=None,
                    help="INT8 quantization-aware fine-tune steps (default: export.int8_fine_tune_steps)")
    ap.add_argument("--compare-plain", action="store_true",
                    help="also export without the fine-tune and score its INT8 parts")
    ap.add_argument("--data", default="sim,eth80", help="which sources, comma-separated")
    ap.add_argument("--retrain", action="store_true", help="train the models even when cached")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    params = load_params(REPO / "params.yaml")
    steps = params.export.int8_fine_tune_steps if args.fine_tune_steps is None else args.fine_tune_steps
    export = params.export.model_copy(update={"calibration_images": args.calibration,
                                              "calibration_method": args.method,
                                              "int8_fine_tune_steps": steps})
    rows: list[dict] = []
    skipped = {}
    for name in args.data.split(","):
        data = {"sim": sim_source, "eth80": eth80_source}[name](params, args)
        if data is None:
            skipped[name] = f"{ETH80} is missing"
            continue
        rows += run_one(name, data, RESULTS / "export_bundles" / name, export, args.threads,
                        params.evaluate.score_threshold, args.compare_plain)
        print(table(rows), flush=True)
    report = {"args": vars(args), "backbone": params.model.backbone, "rows": rows, "skipped": skipped,
              "table": table(rows) if rows else ""}
    write_result(RESULTS / "export_speed.json", report, indent=1)
    (RESULTS / "export_speed.md").write_text(report["table"] + "\n")
    print(report["table"] or f"nothing run: {skipped}")
    return report


if __name__ == "__main__":
    main()
