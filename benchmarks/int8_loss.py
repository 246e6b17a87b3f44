"""Where the INT8 bundle's mAP50 is lost: the INT8 backbone with some convolutions' weights
left in float (their weight Q/DQ pair bypassed), everything else as exported.

    python -m benchmarks.int8_loss [--data sim,eth80] [--images 0] [--train-s 150] [--fold 5]

Runs on the bundles and cached models that ``python -m benchmarks.export_speed`` left in
``benchmarks/results/`` (run that first, with the same params, ``--train-s`` and ``--fold``:
other values would train the models anew). For each data source it scores
the INT8 backbone as exported, with float depthwise weights, with float pointwise/full weights,
and with every weight in float (then only the activations are INT8), beside the FP32 bundle.
A diagnosis, not a DPU configuration: the DPU has no float weights. Prints a table and writes
``benchmarks/results/int8_loss.json``.
"""

from __future__ import annotations

import argparse
import json
import shutil
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

import onnx

from benchmarks.common import RESULTS, write_result
from benchmarks.export_speed import REPO, _scores, eth80_source, sim_source
from ml.config import load_params
from ml.edge import EdgeDetector, read_rgb
from ml.edge.runtime import file_sha256

BACKBONE_INT8 = "backbone_rpn.int8.onnx"


def _group(node: onnx.NodeProto) -> int:
    return next((a.i for a in node.attribute if a.name == "group"), 1)


VARIANTS: dict[str, Callable[[onnx.NodeProto], bool]] = {
    "as exported": lambda conv: False,
    "depthwise weights float": lambda conv: _group(conv) > 1,
    "other weights float": lambda conv: _group(conv) == 1,
    "all weights float": lambda conv: True,
}


def float_weights(model: onnx.ModelProto, pick: Callable[[onnx.NodeProto], bool]) -> int:
    """Point each picked Conv of the QDQ ``model`` at its float weight, past the weight's
    QuantizeLinear/DequantizeLinear pair; returns how many."""
    producers = {out: node for node in model.graph.node for out in node.output}
    changed = 0
    for conv in (n for n in model.graph.node if n.op_type == "Conv" and pick(n)):
        dq = producers.get(conv.input[1])
        q = producers.get(dq.input[0]) if dq is not None and dq.op_type == "DequantizeLinear" else None
        if q is not None and q.op_type == "QuantizeLinear":
            conv.input[1] = q.input[0]
            changed += 1
    return changed


def _score(bundle: Path, precision: str, data: dict[str, Any]) -> dict[str, Any]:
    edge = EdgeDetector(bundle, precision)
    dets = [(d.boxes, d.labels, d.scores) for d in (edge.detect(read_rgb(p)) for p in data["files"])]
    return _scores(dets, data["targets"], data["model"].classes)


def run_one(name: str, data: dict[str, Any], bundle: Path) -> list[dict[str, Any]]:
    fp32 = _score(bundle, "fp32", data)
    rows = [{"data": name, "variant": "FP32 bundle", "convs": 0, **fp32}]
    for variant, pick in VARIANTS.items():
        with tempfile.TemporaryDirectory() as tmp:
            copy = Path(tmp) / "bundle"
            shutil.copytree(bundle, copy)
            model = onnx.load(str(copy / BACKBONE_INT8))
            convs = float_weights(model, pick)
            onnx.save(model, str(copy / BACKBONE_INT8))
            manifest = json.loads((copy / "manifest.json").read_text())
            manifest["sha256"][BACKBONE_INT8] = file_sha256(copy / BACKBONE_INT8)
            (copy / "manifest.json").write_text(json.dumps(manifest))
            rows.append({"data": name, "variant": f"INT8, {variant}", "convs": convs,
                         **_score(copy, "int8", data)})
    for row in rows:
        row["vs_fp32"] = round(100 * (row["map50"] - fp32["map50"]), 1)
    return rows


def table(rows: list[dict[str, Any]]) -> str:
    lines = ["| data | backbone | convs in float | mAP50 | vs FP32, points | worst class |",
             "|---|---|---|---|---|---|"]
    for r in rows:
        worst = min(r["per_class_ap50"], key=r["per_class_ap50"].get)
        lines.append(f"| {r['data']} | {r['variant']} | {r['convs']} | {r['map50']:.3f} | "
                     f"{r['vs_fp32']:+.1f} | {worst} {r['per_class_ap50'][worst]:.3f} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> dict[str, Any]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", default="sim,eth80", help="which sources, comma-separated")
    ap.add_argument("--images", type=int, default=0, help="test images per data source (0: all)")
    ap.add_argument("--train-s", type=float, default=150.0, help="as given to export_speed")
    ap.add_argument("--fold", type=int, default=5, choices=range(1, 6), help="as given to export_speed")
    args = ap.parse_args(argv)
    params = load_params(REPO / "params.yaml")
    source_args = argparse.Namespace(train_s=args.train_s, fold=args.fold, images=args.images,
                                     calibration=params.export.calibration_images, retrain=False)
    rows: list[dict[str, Any]] = []
    skipped = {}
    for name in args.data.split(","):
        bundle = RESULTS / "export_bundles" / name
        if not (bundle / BACKBONE_INT8).is_file():
            skipped[name] = f"{bundle} has no INT8 backbone: run python -m benchmarks.export_speed"
            continue
        data = {"sim": sim_source, "eth80": eth80_source}[name](params, source_args)
        if data is None:
            skipped[name] = "ETH-80 is missing"
            continue
        rows += run_one(name, data, bundle)
        print(table(rows), flush=True)
    report = {"args": vars(args), "rows": rows, "skipped": skipped, "table": table(rows) if rows else ""}
    write_result(RESULTS / "int8_loss.json", report, indent=1)
    print(report["table"] or f"nothing run: {skipped}")
    return report


if __name__ == "__main__":
    main()
