"""How sure the gate can be: AP50 per class on resamples of the gate's own images.

The judge's AP50 figures come from the COCO evaluator (:mod:`ml.evaluation`). A gate of one
instance a class holds ~40 boxes of it, where one box moves AP50 by ~2.5 points, so a drop of
a few points may be the sample rather than the candidate. The *paired bootstrap* asks: drawing
the gate's images again with replacement, ``resamples`` times, and scoring both models on each
draw, how far does each class's AP50 (and the champion-minus-candidate drop) spread?

Re-running the COCO evaluator per draw would cost ~0.1 s each. Instead the detections are
matched to the ground truth once, by COCO's rule (per image and class, in score order, at most
``max_dets``, each to the unmatched box of highest IoU >= the threshold), and a draw only
re-weights the images: its AP is COCO's 101-point interpolated precision over the weighted
cumulative true and false positives. With unit weights it is the evaluator's AP50
(``tests/ml/learn/test_learn_paired_ap.py``); a thousand draws of a 200-image gate cost tens of
milliseconds.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np
import torch
from torchvision.ops import box_iou

RECALL_POINTS = np.linspace(0.0, 1.0, 101)  # COCO's recThrs


@dataclass(frozen=True)
class ClassMatches:
    """One class's detections over the gate, matched once.

    ``image``: each detection's image (index into the gate's images), ``tp``: whether it matched
    a box, both in descending score order (stable: as COCO's mergesort); ``n_gt``: that class's
    boxes per image (``[n_images]``)."""

    image: np.ndarray
    tp: np.ndarray
    n_gt: np.ndarray


def match_classes(predictions: Sequence[Mapping[str, torch.Tensor]],
                  targets: Sequence[Mapping[str, torch.Tensor]], labels: Sequence[int], n_images: int,
                  image_index: Sequence[int] | None = None, iou_threshold: float = 0.5,
                  max_dets: int = 100) -> dict[int, ClassMatches]:
    """Match each of ``labels``' detections (``boxes``, ``labels``, ``scores``) to its target
    boxes (``boxes``, ``labels``), image by image; ``image_index`` places the i-th prediction's
    image among ``n_images`` (default: in order)."""
    index = range(len(predictions)) if image_index is None else image_index
    found: dict[int, list[tuple[np.ndarray, np.ndarray, np.ndarray]]] = {c: [] for c in labels}
    n_gt = {c: np.zeros(n_images, np.int64) for c in labels}
    for i, prediction, target in zip(index, predictions, targets, strict=True):
        det_labels = prediction["labels"].numpy()
        gt_labels = target["labels"].numpy()
        present = [c for c in labels if (det_labels == c).any() or (gt_labels == c).any()]
        if not present:
            continue
        scores = prediction["scores"].float().numpy()
        iou = box_iou(prediction["boxes"].reshape(-1, 4).float(),
                      target["boxes"].reshape(-1, 4).float()).numpy()
        for c in present:
            gts = np.flatnonzero(gt_labels == c)
            n_gt[c][i] += len(gts)
            dets = np.flatnonzero(det_labels == c)
            dets = dets[np.argsort(-scores[dets], kind="mergesort")][:max_dets]
            found[c].append((scores[dets], np.full(len(dets), i, np.int64),
                             _greedy(iou[np.ix_(dets, gts)], iou_threshold)))
    out = {}
    for c in labels:
        parts = found[c]
        score = np.concatenate([p[0] for p in parts]) if parts else np.zeros(0)
        order = np.argsort(-score, kind="mergesort")
        image = np.concatenate([p[1] for p in parts])[order] if parts else np.zeros(0, np.int64)
        tp = np.concatenate([p[2] for p in parts])[order] if parts else np.zeros(0, bool)
        out[c] = ClassMatches(image, tp, n_gt[c])
    return out


def match_class(predictions: Sequence[Mapping[str, torch.Tensor]],
                targets: Sequence[Mapping[str, torch.Tensor]], label: int, n_images: int,
                image_index: Sequence[int] | None = None, iou_threshold: float = 0.5) -> ClassMatches:
    """:func:`match_classes` for one label."""
    return match_classes(predictions, targets, [label], n_images, image_index, iou_threshold)[label]


def _greedy(iou: np.ndarray, threshold: float) -> np.ndarray:
    """COCO's matching of score-ordered detections (the rows of ``iou``) to boxes (its columns):
    whether each took a box."""
    taken = np.zeros(iou.shape[1], bool)
    out = np.zeros(iou.shape[0], bool)
    if not iou.size:
        return out
    for d in range(iou.shape[0]):
        row = np.where(taken, -1.0, iou[d])
        best = int(np.argmax(row))
        if row[best] >= threshold:
            taken[best] = out[d] = True
    return out


def weighted_ap(matches: ClassMatches, weights: np.ndarray) -> np.ndarray:
    """AP of the class under each row of ``weights`` (``[draws, n_images]``: how many times
    each image is in the draw); NaN for a draw without a box of the class (COCO's -1)."""
    weights = np.atleast_2d(weights).astype(np.float64)
    n_gt = weights @ matches.n_gt
    out = np.full(len(weights), np.nan)
    if not len(matches.tp):
        out[n_gt > 0] = 0.0
        return out
    w = weights[:, matches.image]  # [draws, detections]
    tps = np.cumsum(w * matches.tp, axis=1)
    fps = np.cumsum(w * ~matches.tp, axis=1)
    with np.errstate(invalid="ignore", divide="ignore"):
        recall = tps / n_gt[:, None]
        precision = tps / (tps + fps + np.spacing(1))
    precision = np.maximum.accumulate(precision[:, ::-1], axis=1)[:, ::-1]  # COCO's envelope
    # COCO reads each recall point r at the first detection whose recall reaches it: the points
    # first reached at detection d are those in (recall[d - 1], recall[d]].
    reached = np.searchsorted(RECALL_POINTS, np.nan_to_num(recall, nan=-1.0), side="right")
    first = np.diff(reached, axis=1, prepend=0)
    has = n_gt > 0
    out[has] = (precision[has] * first[has]).sum(axis=1) / len(RECALL_POINTS)
    return out


def resample_weights(n_images: int, draws: int, seed: int = 0) -> np.ndarray:
    """``[draws, n_images]`` counts: each row a bootstrap draw of ``n_images`` images."""
    rng = np.random.default_rng(seed)
    return rng.multinomial(n_images, np.full(n_images, 1.0 / n_images), size=draws).astype(np.float64)


def bootstrap_ap(predictions: Sequence[Mapping[str, torch.Tensor]],
                 targets: Sequence[Mapping[str, torch.Tensor]], classes: Sequence[str],
                 weights: np.ndarray, image_index: Sequence[int] | None = None,
                 iou_threshold: float = 0.5) -> dict[str, np.ndarray]:
    """Class name -> its AP50 under each draw of ``weights`` (``[draws, n_images]``, see
    :func:`resample_weights`); ``image_index`` as in :func:`match_class` (a model judged on a
    part of the gate: its images' places among all of it)."""
    labels = list(range(1, len(classes) + 1))
    matches = match_classes(predictions, targets, labels, weights.shape[1], image_index, iou_threshold)
    return {name: weighted_ap(matches[label], weights) for label, name in zip(labels, classes, strict=True)}
