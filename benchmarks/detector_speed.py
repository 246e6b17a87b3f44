"""Training-step and inference speed of every backbone x head on this machine.

    python -m benchmarks.detector_speed [--threads N] [--steps N] [--device cpu|cuda]
                                        [--backbones a,b]

A batch of 4 synthetic 576x432 images (the cell camera's size) with 1-3 boxes each, resized by
the detector to the default ``min_size``; SGD steps after 2 warm-up steps; inference one image
at a time in eval mode. Prints min and median wall time (a shared machine is noisy: the min is
the machine's speed, the median what a run sees) and the median CPU time of the process (with
``--threads 1`` a load-independent measure of the work). The first rows go from the CPU default
as it was before (320 px, 64 RoIs per image, NCHW weights) to today's, one change at a time,
measured in the same run for the ratios.
Writes ``benchmarks/results/detector_speed.json``.
"""

from __future__ import annotations

import argparse
import statistics
import time

import torch

from benchmarks.common import RESULTS, write_result
from ml.config import ModelParams
from ml.detector import BACKBONES, HEADS, build_detector

CLASSES = ["apple", "tomato", "lime", "lemon", "banana"]
BEFORE = {"min_size": 320, "max_size": 427, "box_batch_size_per_image": 64}  # until commit e75892e
# (row label, ModelParams overrides, NCHW weights): the old default, then one change at a time
LADDER = [
    ("old defaults", BEFORE, True),
    ("old + NHWC", BEFORE, False),
    ("old + NHWC + 32 RoIs", {"min_size": 320, "max_size": 427}, False),
]


def _batch(n: int, generator: torch.Generator):
    images, targets = [], []
    for _ in range(n):
        images.append(torch.rand(3, 432, 576, generator=generator))
        k = int(torch.randint(1, 4, (), generator=generator))
        xy = torch.rand(k, 2, generator=generator) * torch.tensor([400.0, 280.0])
        wh = 60 + torch.rand(k, 2, generator=generator) * 100
        targets.append({"boxes": torch.cat([xy, xy + wh], 1),
                        "labels": torch.randint(1, 6, (k,), generator=generator)})
    return images, targets


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def measure(backbone: str, head: str, steps: int, device: torch.device,
            overrides: dict | None = None, nchw: bool = False) -> dict[str, float]:
    """Seconds per SGD step and per inference, with ``overrides`` of the default ModelParams
    and, with ``nchw``, the weights in the NCHW layout instead of the detector's NHWC."""
    torch.manual_seed(0)
    generator = torch.Generator().manual_seed(0)
    params = ModelParams(backbone=backbone, backbone_weights=ModelParams.weights_for(backbone), head=head,
                         **(overrides or {}))
    model = build_detector(CLASSES, params).to(device)
    if nchw:
        model = model.to(memory_format=torch.contiguous_format)
    optimizer = torch.optim.SGD([p for p in model.parameters() if p.requires_grad], lr=1e-3, momentum=0.9)
    images, targets = _batch(4, generator)
    images = [im.to(device) for im in images]
    targets = [{k: v.to(device) for k, v in t.items()} for t in targets]
    model.train()
    times, cpu = [], []
    for i in range(steps + 2):
        _sync(device)
        t0 = time.perf_counter()
        c0 = time.process_time()
        loss = sum(model(images, targets).values())
        optimizer.zero_grad(set_to_none=True)
        loss.backward()
        optimizer.step()
        _sync(device)
        if i >= 2:
            times.append(time.perf_counter() - t0)
            cpu.append(time.process_time() - c0)
    model.eval()
    infer = []
    with torch.inference_mode():
        for i in range(steps + 2):
            _sync(device)
            t0 = time.perf_counter()
            model([images[i % 4]])
            _sync(device)
            if i >= 2:
                infer.append(time.perf_counter() - t0)
    params = sum(p.numel() for p in model.parameters()) / 1e6
    return {"step_min_s": min(times), "step_median_s": statistics.median(times),
            "img_per_s": 4 / statistics.median(times), "step_cpu_s": statistics.median(cpu),
            "infer_min_ms": 1000 * min(infer),
            "infer_median_ms": 1000 * statistics.median(infer), "params_m": params}


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--threads", type=int, default=None)
    parser.add_argument("--steps", type=int, default=4)
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--backbones", default=",".join(BACKBONES))
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    device = torch.device(args.device)
    default = ModelParams()
    print(f"device {device}, threads {torch.get_num_threads()}, batch 4 x 576x432 -> "
          f"{default.min_size} short side")
    print(f"{'backbone':45} {'head':5} {'params M':>8} {'step min s':>10} {'step med s':>10} "
          f"{'img/s':>6} {'cpu s':>6} {'infer min ms':>12} {'infer med ms':>12}")
    runs = [(f"{default.backbone} ({label})", default.backbone, default.head, overrides, nchw)
            for label, overrides, nchw in LADDER]
    runs += [(b, b, h, None, False) for b in args.backbones.split(",") for h in HEADS]
    rows = []
    for name, backbone, head, overrides, nchw in runs:
        r = {"backbone": name, "head": head,
             **measure(backbone, head, args.steps, device, overrides, nchw)}
        rows.append(r)
        print(f"{r['backbone']:45} {head:5} {r['params_m']:8.1f} {r['step_min_s']:10.2f} "
              f"{r['step_median_s']:10.2f} {r['img_per_s']:6.2f} {r['step_cpu_s']:6.2f} "
              f"{r['infer_min_ms']:12.0f} {r['infer_median_ms']:12.0f}", flush=True)
    out = write_result(RESULTS / "detector_speed.json", {
        "device": str(device), "threads": torch.get_num_threads(), "min_size": default.min_size,
        "before": BEFORE, "rows": rows})
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
