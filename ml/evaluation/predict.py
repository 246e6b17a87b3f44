"""Running a detector over images and datasets: detections as CPU tensors, with the forward
time (batched, ``torch.inference_mode``) and without image decoding.
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import nn

from ml.engine.data import DetectionDataset, read_image
from ml.progress import ProgressFn

# boxes [n, 4], labels [n], scores [n] (CPU tensors), class_names; with an objreg detector also
# feature_norm [n] (||F(x)|| of each detection's RoI), proposal_index [n] and, on an FPN backbone,
# body_features [n, C] (ml.detector.features.pool_body)
Prediction = dict[str, Any]
ImageInput = torch.Tensor | np.ndarray | str | Path


def image_tensor(image: ImageInput) -> torch.Tensor:
    """``image`` (a path, an HxWx3 RGB array or a [3, H, W] tensor) as a float [3, H, W] tensor
    in 0-1."""
    if isinstance(image, str | Path):
        return read_image(image)
    if isinstance(image, np.ndarray):
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"expected an HxWx3 RGB array, got shape {image.shape}")
        tensor = torch.from_numpy(np.ascontiguousarray(image)).permute(2, 0, 1)
        return tensor.float().div(255.0) if image.dtype == np.uint8 else tensor.float()
    if isinstance(image, torch.Tensor):
        if image.dim() != 3 or image.shape[0] != 3:
            raise ValueError(f"expected a [3, H, W] tensor, got {tuple(image.shape)}")
        return image.float().div(255.0) if image.dtype == torch.uint8 else image.float()
    raise TypeError(f"cannot use a {type(image).__name__} as an image")


def _device_of(model: nn.Module) -> torch.device:
    return next(model.parameters()).device


def class_names(model: nn.Module) -> list[str]:
    """The detector's class names, in label order (label 1 is the first); [] for a bare model."""
    return list(getattr(model, "classes", []))


@contextlib.contextmanager
def _predicting(model: nn.Module):
    """Eval mode, and F(x) per detection in the outputs (objreg's RoI heads), while inside; the
    model's mode and ``return_features`` are restored after."""
    heads = getattr(model, "roi_heads", None)
    has_features = hasattr(heads, "return_features")
    was_training, had_features = model.training, has_features and heads.return_features
    model.eval()
    if has_features:
        heads.return_features = True
    try:
        yield
    finally:
        if has_features:
            heads.return_features = had_features
        model.train(was_training)


@torch.inference_mode()
def _forward_timed(
    model: nn.Module, images: Sequence[torch.Tensor], device: torch.device
) -> tuple[list[dict[str, torch.Tensor]], float]:
    batch = [im.to(device) for im in images]
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    t0 = time.perf_counter()
    outputs = model(batch)
    if device.type == "cuda":
        torch.cuda.synchronize(device)
    return outputs, time.perf_counter() - t0


def _to_prediction(output: Mapping[str, torch.Tensor], classes: Sequence[str], thr: float,
                   features: bool = False) -> Prediction:
    keep = output["scores"] >= thr
    labels = output["labels"][keep].cpu()
    prediction = {
        "boxes": output["boxes"][keep].float().cpu(),
        "labels": labels,
        "scores": output["scores"][keep].float().cpu(),
        "class_names": [classes[i - 1] if 0 < i <= len(classes) else str(i) for i in labels.tolist()],
    }
    if "features" in output:
        prediction["feature_norm"] = output["features"][keep].float().norm(dim=1).cpu()
        prediction["proposal_index"] = output["proposal_index"][keep].cpu()
        if features:
            prediction["features"] = output["features"][keep].float().cpu()
    if "body_features" in output:  # what the unknown-object rule compares (ml.openset.rejection)
        prediction["body_features"] = output["body_features"][keep].float().cpu()
    return prediction


def predict(
    model: nn.Module,
    images: Sequence[ImageInput],
    score_threshold: float = 0.0,
    *,
    batch_size: int = 4,
    device: torch.device | str | None = None,
    progress: ProgressFn | None = None,
) -> list[Prediction]:
    """Detections per image: dicts of ``boxes`` ``[n, 4]`` (x1, y1, x2, y2 pixels of the input),
    ``labels`` (1-based), ``scores`` (CPU tensors) and ``class_names``, with ``score >=
    score_threshold``.

    ``images`` are ``[3, H, W]`` tensors (float 0-1 or uint8), ``HxWx3`` RGB arrays, or paths.
    The model's train/eval mode is restored afterwards. ``progress(done, total)`` is called
    after each batch.
    """
    device = torch.device(device) if device is not None else _device_of(model)
    classes = class_names(model)
    results: list[Prediction] = []
    with _predicting(model):
        for start in range(0, len(images), batch_size):
            chunk = [image_tensor(im) for im in images[start : start + batch_size]]
            outputs, _ = _forward_timed(model, chunk, device)
            results.extend(_to_prediction(o, classes, score_threshold) for o in outputs)
            if progress is not None:
                progress(len(results), len(images))
    return results


def predict_dataset(
    model: nn.Module,
    dataset: DetectionDataset,
    *,
    batch_size: int = 4,
    device: torch.device | str | None = None,
    max_images: int | None = None,
    progress: ProgressFn | None = None,
    features: bool = False,
) -> tuple[list[Prediction], list[dict[str, torch.Tensor]], list[float]]:
    """``(predictions, targets, seconds_per_image)`` over ``dataset`` (no score threshold);
    ``progress(done, total)`` after each batch. ``features``: each prediction also holds F(x)
    of its detections, ``features`` ``[n, D]``."""
    device = torch.device(device) if device is not None else _device_of(model)
    classes = class_names(model)
    n = len(dataset) if max_images is None else min(len(dataset), max_images)
    predictions: list[Prediction] = []
    targets: list[dict[str, torch.Tensor]] = []
    seconds: list[float] = []
    with _predicting(model):
        for start in range(0, n, batch_size):
            items = [dataset[i] for i in range(start, min(n, start + batch_size))]
            outputs, took = _forward_timed(model, [im for im, _ in items], device)
            predictions.extend(_to_prediction(o, classes, 0.0, features) for o in outputs)
            targets.extend(t for _, t in items)
            seconds.extend([took / len(items)] * len(items))
            if progress is not None:
                progress(len(predictions), n)
    return predictions, targets, seconds
