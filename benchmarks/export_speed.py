"""FPGA export: latency and accuracy of torch eager vs the edge runtime in ONNX FP32 and INT8.

Two trained mobilenet_v3_large_fpn + conv-head detectors (the only trained ones this CPU could
afford; the labelling benchmark made them, ``benchmarks/results/cache``):

* **sim**: the one-class ("object") learned labeler trained on the base scenes, run on simulated
  capture sessions of 4 kinds it never saw (``cache/sessions/sim-30``); INT8 calibrated on base
  scenes (its training images).
* **eth80**: the same further trained on ETH-80 instances 1-3 (RPN too), run on instances 4-5 of
  ``../shared/data/eth80``; calibrated on instances 1-3.

Per image: wall time of torch eager (``model([image])``) and of the edge runtime (preprocess,
DPU parts in onnxruntime, numpy CPU part; the CPU part's share of the wall time shown), one image
at a time, median over the images; also the process CPU time (all threads), which a loaded
machine disturbs less than the wall time. Accuracy: mAP50 (``ml.evaluation.evaluate_predictions``)
and the FP32 edge runtime's match to torch (same label, IoU >= 0.99, score within 1e-3).

``python -m benchmarks.export_speed [--images 40] [--calibration 16] [--threads 2]``; prints a
table, writes ``benchmarks/results/export_speed.json`` and ``.md``.
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch

from ml.config import ExportParams
from ml.detector.checkpoint import load_checkpoint
from ml.edge import EdgeDetector, read_rgb
from ml.evaluation import evaluate_predictions
from ml.export import export_bundle
from ml.export.calibration import torch_detections
from ml.export.verify import match_report

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "benchmarks" / "results"
CACHE = RESULTS / "cache"
ETH80 = REPO.parent / "shared" / "data" / "eth80"


def _spread(items: list, n: int) -> list:
    step = max(1, len(items) // n)
    return items[::step][:n]


def sim_data(n: int, n_cal: int) -> dict[str, Any] | None:
    """Simulated capture views with their boxes, and base scenes to calibrate on."""
    sessions = sorted((CACHE / "sessions" / "sim-30").glob("*/ground_truth.csv"))
    ckpt = CACHE / "labeler-sim" / "last.pt"
    if not sessions or not ckpt.is_file():
        return None
    rows = pd.concat([pd.read_csv(c).assign(root=str(c.parent)) for c in sessions])
    rows = rows.iloc[_spread(list(range(len(rows))), n)]
    files = [Path(r) / f for r, f in zip(rows["root"], rows["file"], strict=True)]
    boxes = rows[["x1", "y1", "x2", "y2"]].to_numpy(np.float32)
    cal = _spread(sorted((CACHE / "base" / "images").glob("*.jpg")), n_cal)
    return {"checkpoint": ckpt, "files": files, "boxes": [b[None] for b in boxes], "calibration": cal}


def eth80_data(n: int, n_cal: int) -> dict[str, Any] | None:
    """ETH-80 instances 4-5 (held out) with their boxes, instances 1-3 to calibrate on."""
    ckpt = CACHE / "labeler-eth80-heads" / "last.pt"
    if not (ETH80 / "boxes.csv").is_file() or not ckpt.is_file():
        return None
    frame = pd.read_csv(ETH80 / "boxes.csv")
    ranks = {inst: i + 1 for _, g in frame.groupby("category")
             for i, inst in enumerate(sorted(g["instance"].unique()))}
    frame["rank"] = frame["instance"].map(ranks)
    test = frame[frame["rank"] >= 4].iloc[_spread(list(range(int((frame["rank"] >= 4).sum()))), n)]
    train = frame[frame["rank"] <= 3]
    return {"checkpoint": ckpt, "files": [ETH80 / p for p in test["image"]],
            "boxes": [b[None] for b in test[["xmin", "ymin", "xmax", "ymax"]].to_numpy(np.float32)],
            "calibration": _spread([ETH80 / p for p in train["image"]], n_cal)}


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
        dets.append((d.boxes, d.labels, d.scores))
    return dets, secs, cpu, proc


def _map50(dets, truth, classes) -> float:
    preds = [{"boxes": torch.from_numpy(b), "labels": torch.from_numpy(lab), "scores": torch.from_numpy(s)}
             for b, lab, s in dets]
    targets = [{"boxes": torch.from_numpy(b), "labels": torch.ones(len(b), dtype=torch.int64)} for b in truth]
    return float(evaluate_predictions(preds, targets, classes, backend="pycocotools").summary["map50"])


def run_one(name: str, data: dict[str, Any], out: Path, params: ExportParams, threads: int) -> list[dict]:
    model = load_checkpoint(data["checkpoint"])
    t0 = time.perf_counter()
    manifest = export_bundle(model, out, params, [read_rgb(p) for p in data["calibration"]],
                             data_version=None, model_info={"checkpoint": str(data["checkpoint"])})
    export_s = time.perf_counter() - t0
    images = [read_rgb(p) for p in data["files"]]
    ref, torch_s, torch_proc = _time_torch(model, images)
    rows = [{"data": name, "runtime": "torch eager", "ms": 1000 * statistics.median(torch_s),
             "cpu_ms": 1000 * statistics.median(torch_proc),
             "cpu_share": None, "map50": _map50(ref, data["boxes"], model.classes), "match": None}]
    for precision in ("fp32", "int8"):
        edge = EdgeDetector(out, precision, threads=threads)
        edge.detect(images[0])  # warm-up (session allocation)
        dets, secs, cpu, proc = _time_edge(edge, images)
        match = match_report(ref, dets) if precision == "fp32" else None
        rows.append({"data": name, "runtime": f"ONNX {precision.upper()}",
                     "ms": 1000 * statistics.median(secs), "cpu_ms": 1000 * statistics.median(proc),
                     "cpu_share": statistics.median(c / s for c, s in zip(cpu, secs, strict=True)),
                     "map50": _map50(dets, data["boxes"], model.classes),
                     "match": match and {k: match[k] for k in ("matched", "n_reference", "n_candidate",
                                                               "min_iou", "max_score_diff")}})
    for row in rows:
        row.update(images=len(images), export_s=round(export_s, 1), dpu_check=manifest["dpu_report"],
                   input=[manifest["input"]["height"], manifest["input"]["width"]])
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| data | runtime | wall ms/image | vs torch | CPU-time ms/image | vs torch | CPU-part share "
             "| mAP50 | FP32 match |", "|---|---|---|---|---|---|---|---|---|"]
    base = {r["data"]: r["ms"] for r in rows if r["runtime"] == "torch eager"}
    base_cpu = {r["data"]: r["cpu_ms"] for r in rows if r["runtime"] == "torch eager"}
    for r in rows:
        share = "" if r["cpu_share"] is None else f"{100 * r['cpu_share']:.0f} %"
        match = "" if not r["match"] else f"{r['match']['matched']}/{r['match']['n_reference']}"
        lines.append(f"| {r['data']} | {r['runtime']} | {r['ms']:.0f} | {base[r['data']] / r['ms']:.2f}x | "
                     f"{r['cpu_ms']:.0f} | {base_cpu[r['data']] / r['cpu_ms']:.2f}x | "
                     f"{share} | {r['map50']:.3f} | {match} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--images", type=int, default=40, help="test images per data source")
    ap.add_argument("--calibration", type=int, default=16, help="INT8 calibration images")
    ap.add_argument("--threads", type=int, default=2, help="torch and onnxruntime threads")
    ap.add_argument("--method", default=ExportParams().calibration_method,
                    choices=["minmax", "percentile", "entropy"], help="INT8 calibration before pow2 rounding")
    args = ap.parse_args(argv)
    torch.set_num_threads(args.threads)
    params = ExportParams(calibration_images=args.calibration, calibration_method=args.method)
    rows: list[dict] = []
    skipped = {}
    for name, loader in (("sim", sim_data), ("eth80", eth80_data)):
        data = loader(args.images, args.calibration)
        if data is None:
            skipped[name] = "no trained model or data in benchmarks/results/cache (run benchmarks.labeling)"
            continue
        rows += run_one(name, data, RESULTS / "export_bundles" / name, params, args.threads)
        print(table(rows), flush=True)
    report = {"args": vars(args), "rows": rows, "skipped": skipped, "table": table(rows) if rows else ""}
    RESULTS.mkdir(parents=True, exist_ok=True)
    (RESULTS / "export_speed.json").write_text(json.dumps(report, indent=1, default=str) + "\n")
    (RESULTS / "export_speed.md").write_text(report["table"] + "\n")
    print(report["table"] or f"nothing run: {skipped}")
    return report


if __name__ == "__main__":
    main()
