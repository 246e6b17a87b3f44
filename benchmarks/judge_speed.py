"""What the judge's pooling and scoring cost, each against the way it was done before.

    python -m benchmarks.judge_speed [--workspace WS] [--pairs N] [--repeats N]

1. RoIAlign: torchvision's CPU ``roi_align`` on 600 RoIs of 256-channel maps at 1 and 2 torch
   threads (its kernel runs on one), and a batch of 4 images' FPN maps pooled by torchvision's
   ``MultiScaleRoIAlign`` against ``ml.detector.pooling.ThreadedMultiScaleRoIAlign``.
2. COCO AP: ``ml.evaluation.metrics`` (COCOeval called directly) against torchmetrics'
   ``MeanAveragePrecision`` on 170 images of 50 detections (the size of a gate), AP50 with
   per-class figures, and each one's import in a fresh interpreter that has torch.
3. With ``--workspace`` (one with a champion, e.g. a first-try base copy): a judgement of its
   gate as a registration runs it (the champion's predictions cached), the two poolers in
   turn, ``--pairs`` times in one process.

Median seconds (min beside); ratios are new / old. Writes ``benchmarks/results/judge_speed.json``.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import time
from collections import OrderedDict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import torch

from benchmarks.common import RESULTS, markdown_table, write_result

IMPORT_SNIPPET = ("import time, torch, torchvision, numpy, pandas; t = time.perf_counter(); "
                  "import {module}; print(time.perf_counter() - t)")


def _timed(fn: Callable[[], Any], repeats: int) -> list[float]:
    fn()  # first calls paid
    times = []
    for _ in range(repeats):
        started = time.perf_counter()
        fn()
        times.append(time.perf_counter() - started)
    return times


def _row(name: str, old: list[float], new: list[float]) -> dict[str, Any]:
    return {"what": name, "old_s": round(statistics.median(old), 4), "old_min_s": round(min(old), 4),
            "new_s": round(statistics.median(new), 4), "new_min_s": round(min(new), 4),
            "ratio": round(statistics.median(new) / statistics.median(old), 3)}


def roi_align_rows(repeats: int) -> list[dict[str, Any]]:
    from torchvision.ops import MultiScaleRoIAlign, roi_align

    from ml.detector.pooling import ThreadedMultiScaleRoIAlign

    g = torch.Generator().manual_seed(0)
    maps = torch.rand(4, 256, 32, 43, generator=g)
    corner = torch.rand(600, 2, generator=g) * 200
    rois = torch.cat([torch.randint(0, 4, (600, 1), generator=g).float(), corner,
                      corner + 10 + torch.rand(600, 2, generator=g) * 100], 1)
    threads = torch.get_num_threads()
    timed = {}
    for n in (1, 2):
        torch.set_num_threads(n)
        timed[n] = _timed(lambda: roi_align(maps, rois, (7, 7), 0.125, 2, False), repeats)
    torch.set_num_threads(max(threads, 2))
    levels = OrderedDict((str(i), torch.rand(4, 256, 32 >> i, 43 >> i, generator=g)) for i in range(4))
    boxes = [torch.cat([c, c + 10 + torch.rand(150, 2, generator=g) * 120], 1)
             for c in (torch.rand(150, 2, generator=g) * 200 for _ in range(4))]
    shapes = [(256, 341)] * 4
    plain, ours = MultiScaleRoIAlign(list(levels), 7, 2), ThreadedMultiScaleRoIAlign(list(levels), 7, 2)
    with torch.inference_mode():
        old = _timed(lambda: plain(levels, boxes, shapes), repeats)
        new = _timed(lambda: ours(levels, boxes, shapes), repeats)
        assert torch.equal(plain(levels, boxes, shapes), ours(levels, boxes, shapes))
    torch.set_num_threads(threads)
    return [_row("roi_align, 600 RoIs: 1 thread -> 2 threads", timed[1], timed[2]),
            _row("box pooling, 4 images x 150 RoIs, 2 threads: torchvision -> threaded", old, new)]


def _detections(images: int, per_image: int):
    g = torch.Generator().manual_seed(1)
    preds, gts = [], []
    for _ in range(images):
        boxes = torch.tensor([[20.0, 20.0, 120.0, 140.0]])
        gts.append({"boxes": boxes, "labels": torch.randint(1, 6, (1,), generator=g)})
        preds.append({"boxes": boxes.repeat(per_image, 1) + torch.randn(per_image, 4, generator=g) * 10,
                      "scores": torch.rand(per_image, generator=g),
                      "labels": torch.randint(1, 6, (per_image,), generator=g)})
    return preds, gts


def ap_rows(repeats: int) -> list[dict[str, Any]]:
    import contextlib
    import io

    from torchmetrics.detection import MeanAveragePrecision

    from ml.evaluation.metrics import _per_class_ap

    preds, gts = _detections(170, 50)

    def torchmetrics_ap50():
        metric = MeanAveragePrecision(box_format="xyxy", iou_thresholds=[0.5], class_metrics=True,
                                      backend="faster_coco_eval")
        metric.update(preds, gts)
        with contextlib.redirect_stdout(io.StringIO()):
            metric.compute()

    old = _timed(torchmetrics_ap50, repeats)
    new = _timed(lambda: _per_class_ap(preds, gts, "faster_coco_eval", [[0.5]]), repeats)
    imports = {module: [float(subprocess.run([sys.executable, "-c", IMPORT_SNIPPET.format(module=module)],
                                             capture_output=True, text=True, check=True).stdout)
                        for _ in range(max(1, repeats // 5))]
               for module in ("torchmetrics.detection", "faster_coco_eval")}
    return [_row("AP50 per class, 170 images x 50 detections: torchmetrics -> COCOeval", old, new),
            _row("import, a fresh interpreter with torch: torchmetrics.detection -> faster_coco_eval",
                 imports["torchmetrics.detection"], imports["faster_coco_eval"])]


def judge_rows(workspace: Path, pairs: int) -> list[dict[str, Any]]:
    """A judgement of ``workspace``'s gate as a registration runs it, plain and threaded pooling
    in turn (plain first in each pair); the workspace's caches are read and may be filled."""
    from benchmarks.common import load_version
    from ml.dataset.versioning import DataRepo
    from ml.detector.pooling import ThreadedMultiScaleRoIAlign
    from ml.learn import registration_gate_images
    from ml.learn.cached_features import feature_store
    from ml.learn.prime import pay_first_calls, rehearse_judgement
    from ml.registry import resolve_checkpoint
    from ml.tracking import connect
    from tasks.learn import prediction_cache

    model, ws, params = load_version(workspace)
    _, version = resolve_checkpoint("champion", ws, connect(ws.mlflow_tracking_uri(params)),
                                    params.detector_model)
    manifest = DataRepo(ws, params.workspace).manifest()
    gate = registration_gate_images(manifest, model.classes, params.learn.old_eval_max_images,
                                    params.learn.unknown_eval_max_images)
    cache = prediction_cache(ws, params.detector_model, str(version.version))
    store = feature_store(model, params.learn, ws.feature_cache_dir)
    pay_first_calls(model, manifest, gate, ws.data_dir, params.evaluate, cache, store)
    splits = ThreadedMultiScaleRoIAlign._splits
    times: dict[str, list[float]] = {"plain": [], "threaded": []}
    try:
        for _ in range(pairs):
            for kind in ("plain", "threaded"):
                ThreadedMultiScaleRoIAlign._splits = splits if kind == "threaded" else (lambda *_: False)
                started = time.perf_counter()
                rehearse_judgement(model, manifest, gate, ws.data_dir, params.evaluate, cache, store)
                times[kind].append(time.perf_counter() - started)
    finally:
        ThreadedMultiScaleRoIAlign._splits = splits
    return [_row(f"a judgement of {len(gate)} gate images: torchvision -> threaded pooling",
                 times["plain"], times["threaded"])]


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--workspace", type=Path, default=None,
                        help="A workspace with a champion: its gate's judgement timed too.")
    parser.add_argument("--pairs", type=int, default=3, help="Judgements of each kind, in turn.")
    parser.add_argument("--repeats", type=int, default=10, help="Timings of each small operation.")
    args = parser.parse_args(argv)
    rows = [*roi_align_rows(args.repeats), *ap_rows(args.repeats)]
    if args.workspace is not None:
        rows += judge_rows(args.workspace, args.pairs)
    print(markdown_table(["what", "old s (min)", "new s (min)", "new / old"],
                         [(r["what"], f"{r['old_s']:.4f} ({r['old_min_s']:.4f})",
                           f"{r['new_s']:.4f} ({r['new_min_s']:.4f})", f"{r['ratio']:.3f}") for r in rows]))
    out = write_result(RESULTS / "judge_speed.json", {"threads": torch.get_num_threads(), "rows": rows})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
