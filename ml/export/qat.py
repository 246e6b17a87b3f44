"""Quantization-aware fine-tuning for the DPU's INT8: the backbone learns weights that its
power-of-two, per-tensor int8 grid reproduces exactly.

The INT8 bundle loses its mAP50 in the backbone's weights (``benchmarks.int8_loss``: with every
weight in float and only the activations in INT8, the simulated cell's model lost 0.1 points
instead of 4.7). A depthwise convolution's channels share one power-of-two scale, and channels
with small weights keep only a few levels of it. The DPU has no per-channel scales, so the
weights must fit the grid instead:

* each convolution of the body and the FPN gets a parametrization that rounds its *folded*
  weight (the convolution times its frozen BatchNorm's per-channel scale, which is what the
  exported ONNX convolution holds) to the int8 grid of the power-of-two scale that
  :func:`ml.export.quantize.pow2_weight_scale` would choose, with a straight-through gradient
  (``torch.fake_quantize_per_tensor_affine``);
* a copy of the detector learns to reproduce the original's FPN maps and the body's coarsest
  map, which the unknown-object rule reads (a distillation: no labels, the original is the
  teacher), on calibration images and their mirror images;
* the parametrizations are then removed, leaving plain weights that lie on the grid. The
  export's own scale choice finds them again and its weight quantization is lossless.

The copy keeps the BatchNorm statistics, the RPN and the box heads of the original. Only the
INT8 parts of a bundle come from it; the FP32 parts stay the registered model's.
"""

from __future__ import annotations

import copy
import time
from collections.abc import Sequence

import numpy as np
import torch
from torch import Tensor, nn
from torch.nn.utils import parametrize

from ml.detector.model import Detector
from ml.edge.runtime import BODY_TOP
from ml.export.parts import fpn_and_body_top
from ml.export.quantize import INT8_RANGE, pow2_weight_scale
from ml.progress import ProgressFn


def _is_norm(module: nn.Module) -> bool:
    """A BatchNorm (torch's, or torchvision's and timm's frozen one): in eval mode, a fixed
    per-channel scale and shift that the export folds into the convolution before it."""
    return isinstance(module, nn.BatchNorm2d) or type(module).__name__.startswith("FrozenBatchNorm")


def norm_scale(norm: nn.Module) -> Tensor:
    """The per-channel factor a BatchNorm in eval mode multiplies its input by."""
    weight = norm.weight if norm.weight is not None else torch.ones_like(norm.running_var)
    return weight * (norm.running_var + norm.eps).rsqrt()


def conv_norm_pairs(module: nn.Module) -> list[tuple[nn.Conv2d, nn.Module | None]]:
    """Every ``Conv2d`` under ``module`` with the BatchNorm that directly follows it among its
    siblings (timm's and torchvision's block layout), or None."""
    pairs = []
    for parent in module.modules():
        children = list(parent.children())
        for i, child in enumerate(children):
            if not isinstance(child, nn.Conv2d):
                continue
            after = children[i + 1] if i + 1 < len(children) else None
            norm = after if after is not None and _is_norm(after) \
                and after.weight.numel() == child.out_channels else None
            pairs.append((child, norm))
    return pairs


def grid_scale(weight: Tensor) -> float:
    """The power-of-two scale the export gives ``weight`` (symmetric int8, least squared error)."""
    w = weight.detach().cpu().numpy()
    absmax = float(np.abs(w).max())
    start = np.array([absmax / ((INT8_RANGE[1] - INT8_RANGE[0]) / 2) or 1.0], dtype=np.float32)
    return float(pow2_weight_scale(w, start)[0])


class FoldedWeightOnGrid(nn.Module):
    """Parametrization: ``weight`` whose folded value ``weight * fold`` lies on the int8 grid of
    its power-of-two scale (straight-through gradient)."""

    def __init__(self, fold: Tensor) -> None:
        super().__init__()
        self.register_buffer("fold", fold.detach().reshape(-1, 1, 1, 1).clone())

    def forward(self, weight: Tensor) -> Tensor:
        folded = weight * self.fold
        scale = grid_scale(folded)
        on_grid = torch.fake_quantize_per_tensor_affine(folded, scale, 0, *INT8_RANGE)
        return on_grid / self.fold


def _attach(backbone: nn.Module) -> list[nn.Conv2d]:
    convs = []
    for conv, norm in conv_norm_pairs(backbone):
        fold = norm_scale(norm) if norm is not None else torch.ones(conv.out_channels)
        if not bool(torch.all(fold != 0)):
            continue  # a channel the BatchNorm zeroes: its weight cannot be unfolded
        parametrize.register_parametrization(conv, "weight", FoldedWeightOnGrid(fold))
        convs.append(conv)
    return convs


def _batches(model: Detector, images: Sequence[np.ndarray], batch_size: int, generator: torch.Generator):
    """Endless batches of the images (and their mirror images), as the backbone sees them."""
    tensors = [torch.from_numpy(im).permute(2, 0, 1).float().div(255.0) for im in images]
    with torch.no_grad():
        normalised = model.transform(tensors)[0].tensors
    pool = torch.cat([normalised, normalised.flip(-1)])
    while True:
        order = torch.randperm(pool.shape[0], generator=generator)
        for start in range(0, len(order) - batch_size + 1, batch_size):
            yield pool[order[start:start + batch_size]]


def _maps(backbone: nn.Module, x: Tensor) -> dict[str, Tensor]:
    """The backbone's FPN maps and, where it has the body + FPN split, the body's coarsest map
    (``body_top``: what the unknown-object rule pools, see :class:`ml.export.parts.BackboneRPNPart`)."""
    if not (hasattr(backbone, "body") and hasattr(backbone, "fpn")):
        out = backbone(x)
        return out if isinstance(out, dict) else {"0": out}
    fpn, body_top = fpn_and_body_top(backbone, x)
    return {**fpn, BODY_TOP: body_top}


def _map_loss(student: dict[str, Tensor], teacher: dict[str, Tensor]) -> Tensor:
    """Mean over the maps of the squared error relative to the teacher's energy."""
    return torch.stack([((student[k] - t) ** 2).mean() / (t ** 2).mean().clamp_min(1e-8)
                        for k, t in teacher.items()]).mean()


def fine_tune_for_int8(model: Detector, images: Sequence[np.ndarray], *, steps: int,
                       lr: float = 1e-4, batch_size: int = 4, seed: int = 0,
                       progress: ProgressFn | None = None) -> tuple[Detector, dict]:
    """A copy of ``model`` whose body and FPN weights lie on the DPU's int8 grid, trained for
    ``steps`` steps to reproduce ``model``'s FPN and top body maps on ``images``.

    Args:
        model: the detector (left unchanged).
        images: RGB ``uint8 [H, W, 3]`` training images of one size (the calibration images).
        steps: optimiser steps (Adam); 0 only rounds the weights onto the grid.
    Returns:
        ``(copy, facts)``: the copy in eval mode with plain weights, and ``facts`` (steps,
        seconds, first and last distillation loss, convolutions on the grid).
    """
    if not images:
        raise ValueError("quantization-aware fine-tuning needs at least one image")
    started = time.perf_counter()
    teacher = model.eval()
    student = copy.deepcopy(model).eval()  # eval: frozen BN either way, no dropout
    student.requires_grad_(False)
    convs = _attach(student.backbone)
    params = [c.parametrizations.weight.original for c in convs]
    for p in params:
        p.requires_grad_(True)
    optimiser = torch.optim.Adam(params, lr=lr)
    generator = torch.Generator().manual_seed(seed)
    batches = _batches(model, images, min(batch_size, 2 * len(images)), generator)
    losses = []
    step = progress or (lambda done, total: None)
    for i in range(steps):
        x = next(batches)
        with torch.no_grad():
            target = _maps(teacher.backbone, x)
        loss = _map_loss(_maps(student.backbone, x), target)
        optimiser.zero_grad(set_to_none=True)
        loss.backward()
        optimiser.step()
        losses.append(float(loss.detach()))
        step(i + 1, steps)
    for conv in convs:
        parametrize.remove_parametrizations(conv, "weight", leave_parametrized=True)
    student.requires_grad_(False)
    facts = {"steps": steps, "seconds": round(time.perf_counter() - started, 1),
             "loss_first": losses[0] if losses else None, "loss_last": losses[-1] if losses else None,
             "convolutions": len(convs), "lr": lr, "images": len(images)}
    return student.eval(), facts
