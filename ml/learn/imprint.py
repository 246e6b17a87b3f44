"""The new class's predictor rows started from its own views instead of at random: weight
imprinting (Qi, Brown and Lowe, "Low-Shot Learning with Imprinted Weights", CVPR 2018), adapted to
a detector's softmax over the old classes and the background.

A registration's budget leaves a few dozen steps, and :func:`ml.detector.model.add_class` starts
the new logit row near zero: the first steps are spent finding the direction that the new
object's RoI features already point in. Imprinting sets it at once, from the box head's features
at the boxes of a few of the new object's training views (their labelled boxes, no proposals):

* the logit row: the mean feature's direction, with the old classes' median row length;
* its bias: so that on those views the new logit is ``margin`` above the highest of the old
  ones (background included), on average;
* the box-delta rows: the old classes' mean (a class-agnostic start).

The box head's features come after a ReLU, so any two classes' mean features point nearly the
same way: a row imprinted from the new object's mean alone also fires on the old objects (on
ETH-80 it took a third of the cows' detections). Given the old objects' features too
(``negatives``, ``new_class_init: contrast``), the row's direction is instead a logistic
regression's between the new boxes and the old ones, and the bias is lowered,
where the two disagree, towards keeping the new logit ``margin`` below the old objects' best.

The old rows are not touched, so the old classes' logits and deltas stay bit-identical before
training (:mod:`ml.detector.heads` keeps the new rows in a group of their own).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import torch
from torchvision.models.detection.transform import resize_boxes

from ml.detector.features import BodyFeatures, stacked_maps
from ml.detector.model import Detector
from ml.engine.data import ImageRecord, read_image


@torch.no_grad()
def box_features(model: Detector, records: Sequence[ImageRecord], data_root: Path, batch_size: int = 4,
                 maps: Callable[[ImageRecord], BodyFeatures] | None = None) -> torch.Tensor:
    """The box head's features ``[n, D]`` at every labelled box of ``records`` (images under
    ``data_root``), at the model's inference resolution. ``maps``: a record's cached body maps
    (a frozen body's, :class:`ml.detector.feature_cache.FeatureStore`), so that only the FPN
    and the box head run on it."""
    was_training = model.training
    model.eval()
    out = []
    try:
        for start in range(0, len(records), batch_size):
            chunk = [r for r in records[start:start + batch_size] if len(r.boxes)]
            if chunk:
                out.append(chunk_box_features(model, chunk, data_root, maps))
    finally:
        model.train(was_training)
    if not out:
        raise ValueError("no labelled box in the views to imprint from")
    return torch.cat(out)


@torch.no_grad()
def chunk_box_features(model: Detector, chunk: Sequence[ImageRecord], data_root: Path,
                       maps: Callable[[ImageRecord], BodyFeatures] | None = None) -> torch.Tensor:
    """``[boxes of chunk, D]``: :func:`box_features` of one batch (the caller puts the model in
    eval), every record's boxes in order."""
    boxes = [torch.as_tensor(r.boxes, dtype=torch.float32) for r in chunk]
    if maps is None:
        images = [read_image(data_root / r.image) for r in chunk]
        batch, targets = model.transform(images, [{"boxes": b} for b in boxes])
        levels, sizes = model.backbone(batch.tensors), batch.image_sizes
        resized = [t["boxes"] for t in targets]
    else:
        entries = [maps(r) for r in chunk]
        levels = model.backbone.fpn(stacked_maps(entries)[0])
        sizes = [e.image_size for e in entries]
        resized = [resize_boxes(b, e.original_size, e.image_size)
                   for b, e in zip(boxes, entries, strict=True)]
    pooled = model.roi_heads.box_roi_pool(levels, resized, sizes)
    return model.roi_heads.box_head(pooled).flatten(1)


@torch.no_grad()
def imprint_new_class(model: Detector, name: str, features: torch.Tensor, margin: float = 1.0,
                      negatives: torch.Tensor | None = None) -> dict[str, float]:
    """Set class ``name``'s rows (the last row group of the predictor, as :func:`add_class` made
    them) from ``features`` ``[n, D]`` of its boxes, and with ``negatives`` ``[m, D]`` (the old
    objects' boxes) discriminatively; returns what was set (for the summary)."""
    label = model.label_of(name)
    predictor = model.roi_heads.box_predictor
    cls, box = predictor.cls_score, predictor.bbox_pred
    weight = cls.weight.view(cls.weight.shape[0], -1)
    old = [i for i in range(1, weight.shape[0]) if i != label]
    scale = weight[old].norm(dim=1).median()
    direction = features.mean(dim=0) if negatives is None else _contrast(features, negatives)
    row = direction / direction.norm().clamp_min(1e-12) * scale

    def best_old(f: torch.Tensor) -> torch.Tensor:
        return (f @ weight[[0, *old]].T + cls.bias[[0, *old]]).max(dim=1).values.mean()

    bias = best_old(features) + margin - (features @ row).mean()
    if negatives is not None:  # where they disagree, halfway to the new logit below the old
        below = best_old(negatives) - margin - (negatives @ row).mean()
        bias = torch.minimum(bias, (bias + below) / 2)
    weight[label] = row
    cls.bias[label] = bias
    deltas = box.weight.view(box.weight.shape[0] // 4, 4, -1)
    deltas[label] = deltas[old].mean(dim=0)
    box.bias.view(-1, 4)[label] = box.bias.view(-1, 4)[old].mean(dim=0)
    return {"boxes": int(features.shape[0]), "row_norm": round(float(scale), 3),
            "bias": round(float(bias), 3)}


def _contrast(features: torch.Tensor, negatives: torch.Tensor) -> torch.Tensor:
    """The direction ``[D]`` that tells ``features`` from ``negatives``: the weights of an
    L2-regularised logistic regression, the two sides weighted alike and the intercept free.
    This is scikit-learn's ``LogisticRegression(C=1, class_weight="balanced")`` objective,
    minimised by torch's L-BFGS (to the same optimum: the problem is strictly convex; ~0.07 s).
    Importing scikit-learn's solver cost a cold registration 1.5 s of its training
    (``tests/ml/learn/test_learn_imprint.py`` holds the two side by side)."""
    x = torch.cat([features, negatives]).double()
    target = torch.cat([torch.ones(len(features)), torch.zeros(len(negatives))]).double()
    balanced = torch.where(target > 0, len(x) / (2 * len(features)), len(x) / (2 * len(negatives)))
    w = torch.zeros(x.shape[1], dtype=torch.float64, requires_grad=True)
    b = torch.zeros((), dtype=torch.float64, requires_grad=True)
    solver = torch.optim.LBFGS([w, b], max_iter=1000, tolerance_grad=1e-7, tolerance_change=1e-9,
                               history_size=20, line_search_fn="strong_wolfe")

    def loss() -> torch.Tensor:
        solver.zero_grad()
        value = 0.5 * w @ w + torch.nn.functional.binary_cross_entropy_with_logits(
            x @ w + b, target, weight=balanced, reduction="sum")
        value.backward()
        return value

    with torch.enable_grad():  # the caller runs under no_grad
        solver.step(loss)
    return w.detach().to(features.dtype)
