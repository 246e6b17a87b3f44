"""Unknown objects: feature-magnitude rejection (the paper's) and the body-distance rule.

**Feature magnitude** (``norm``): a detection whose ||F(x)|| is below a threshold is unknown.
The objectosphere loss pulls background and unknown RoIs to ||F|| = 0 and known ones beyond
xi, so a small magnitude says "not a known object" even when the softmax is confident. The
threshold is fitted on *training* images only: the ``quantile`` (default 5 %) of ||F|| over the
true-positive detections there (score >= ``score_threshold``, IoU >= 0.5 with a box of the
same class), i.e. the rule keeps about 95 % of the known objects it detected in training.

**Body distance** (``body_mahalanobis``, the service default): a detection is unknown when the
body's map under its box (``body_features``, :func:`ml.detector.features.pool_body`) is far from
its predicted class's: the squared Mahalanobis distance to that class's mean, with one covariance
shared by the classes (Ledoit-Wolf, scikit-learn), above a threshold. The threshold is the
``1 - quantile`` quantile of the distances of true positives *held out* from the fit (four
contiguous folds per class: neighbouring views of one object fall in one fold), since a fitted
object is always near its own mean. With ``per_class`` (the default since 2026-12-20) each class's
distances are first divided by its median held-out distance (``scales``), a threshold per class:
on eight standard models that detect it called no fruit photo and no unseen ETH-80 pear a known
class (one threshold: up to 0.22 and 0.80 per image; the ||F|| rule: 0.17-0.72 photos), at a
cost of one known box in one run; with the box's cells pooled by mean and max (since 2026-12-20)
twelve models lost no known box (``benchmarks.openset_rejection``, docs/openset.md).

In service the fitted rule (:func:`fit_rule`) is kept with the model: the base-training flow fits
it on training images (:func:`fit_unknown_rejection`), the learn flow on the gate images its
judge has already run the candidate on (no extra forward pass in the minute). ``objreg detect``
then reports what the rule calls unknown as ``unknown`` (:func:`label_unknowns`).
"""

from __future__ import annotations

import base64
import functools
import logging
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TypedDict, Unpack

import numpy as np
import pandas as pd
import torch
from torch import nn
from torchvision.ops import box_iou, nms

from ml.config import EvaluateParams
from ml.engine.data import DetectionDataset, image_records
from ml.sampling import evenly_spaced

log = logging.getLogger(__name__)


def predict_with_features(
    model: nn.Module, dataset: DetectionDataset, *, batch_size: int = 4, max_images: int | None = None
) -> tuple[list[dict[str, torch.Tensor]], list[dict[str, torch.Tensor]]]:
    """``(predictions, targets)`` over ``dataset``; each prediction holds ``boxes`` ``[n, 4]``,
    ``labels`` ``[n]``, ``scores`` ``[n]`` and ``feature_norm`` ``[n]`` (||F(x)|| of the
    detection's RoI), all CPU tensors (:func:`ml.evaluation.predict_dataset`)."""
    from ml.evaluation import predict_dataset  # ml.evaluation imports ml.openset.metrics

    predictions, targets, _ = predict_dataset(model, dataset, batch_size=batch_size,
                                              max_images=max_images)
    return predictions, targets


def fit_magnitude_threshold(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    *,
    quantile: float = 0.05,
    score_threshold: float = 0.5,
    iou_threshold: float = 0.5,
) -> float:
    """The ``quantile`` of ||F|| over true-positive detections (see module doc); 0.0 (reject
    nothing) when there are none."""
    if not 0.0 <= quantile < 1.0:
        raise ValueError(f"quantile must be in [0, 1), got {quantile}")
    norms = true_positive_norms(predictions, targets, score_threshold=score_threshold,
                                iou_threshold=iou_threshold)
    if not norms:
        log.warning("no true-positive detections on the training images: magnitude threshold 0")
        return 0.0
    return float(np.quantile(np.asarray(norms), quantile))


def true_positive_norms(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    *,
    score_threshold: float = 0.5,
    iou_threshold: float = 0.5,
) -> list[float]:
    """||F|| of the detections with score >= ``score_threshold`` that overlap a box of their own
    class with IoU >= ``iou_threshold``."""
    norms: list[float] = []
    for p, t in zip(predictions, targets, strict=True):
        keep = (p["scores"] >= score_threshold) & own_class_matches(p, t, iou_threshold)
        norms.extend(p["feature_norm"][keep].tolist())
    return norms


def _select(prediction: Mapping[str, Any], keep: torch.Tensor) -> dict[str, Any]:
    """``prediction`` with only the detections where ``keep`` (tensors and per-detection lists)."""
    n = len(keep)
    out: dict[str, Any] = {}
    for key, value in prediction.items():
        if isinstance(value, torch.Tensor) and value.shape[:1] == (n,):
            out[key] = value[keep]
        elif isinstance(value, list) and len(value) == n:
            out[key] = [v for v, k in zip(value, keep.tolist(), strict=True) if k]
        else:
            out[key] = value
    return out


def reject_by_magnitude(
    predictions: Sequence[Mapping[str, Any]], threshold: float
) -> list[dict[str, Any]]:
    """Copies of ``predictions`` without the detections whose ``feature_norm`` < ``threshold``."""
    return [_select(p, p["feature_norm"] >= threshold) for p in predictions]


# -- in service: a fitted rule kept with the model, applied by ``objreg detect`` ----------------
UNKNOWN_MODES = ("report", "drop", "off")


def rejection_rule(threshold: float, quantile: float, true_positives: int, fitted_on: str) -> dict[str, Any]:
    """The JSON a model keeps (checkpoint sidecar ``unknown_rejection``, export manifest): a
    detection with ||F(x)|| below ``threshold`` is not one of the known classes."""
    return {"threshold": float(threshold), "quantile": float(quantile),
            "true_positives": int(true_positives), "fitted_on": fitted_on}


def fit_rejection_rule(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    fitted_on: str,
    *,
    quantile: float = 0.05,
    score_threshold: float = 0.5,
    iou_threshold: float = 0.5,
) -> dict[str, Any] | None:
    """:func:`rejection_rule` from the true positives among ``predictions`` (which carry
    ``feature_norm``); None when there are none (no rule rather than a threshold of 0)."""
    norms = true_positive_norms(predictions, targets, score_threshold=score_threshold,
                                iou_threshold=iou_threshold)
    if not norms:
        return None
    return rejection_rule(float(np.quantile(np.asarray(norms), quantile)), quantile, len(norms),
                          fitted_on)


NORM, BODY = "norm", "body_mahalanobis"
MIN_TRUE_POSITIVES = 8  # fewer: no body rule (its covariance and held-out threshold need more)


def _encode(array: np.ndarray) -> str:
    return base64.b64encode(np.ascontiguousarray(array, dtype="<f4").tobytes()).decode("ascii")


def _decode(text: str, shape: Sequence[int]) -> np.ndarray:
    return np.frombuffer(base64.b64decode(text), dtype="<f4").reshape(shape).astype(np.float64)


@dataclass(frozen=True)
class BodyRule:
    """Squared Mahalanobis distance of ``body_features`` to the predicted class's mean, divided
    by that class's scale when the rule has scales (a threshold per class)."""

    means: np.ndarray  # [K, C], row k-1 for label k; NaN for a class without true positives
    precision: np.ndarray  # [C, C], the inverse of the shared covariance
    # [K]: each class's median held-out distance (its spread), or None: one threshold for all
    scales: np.ndarray | None = None

    @classmethod
    def fit(cls, features: np.ndarray, labels: np.ndarray, num_classes: int) -> BodyRule:
        from sklearn.covariance import LedoitWolf  # scikit-learn: only when a rule is fitted

        means = np.full((num_classes, features.shape[1]), np.nan)
        for label in np.unique(labels):
            means[label - 1] = features[labels == label].mean(axis=0)
        centred = features - means[labels - 1]
        return cls(means, LedoitWolf().fit(centred).precision_)

    def comparable(self, features: np.ndarray) -> np.ndarray:
        """``features`` as the rule was fitted: a rule of ``C`` channels given ``2C`` (fitted
        before 2026-12-20, on the averaged map alone) compares their first half, the mean."""
        features = np.asarray(features, np.float64)
        channels = self.means.shape[1]
        return features[:, :channels] if features.shape[1] == 2 * channels else features

    def distances(self, features: np.ndarray, labels: np.ndarray) -> np.ndarray:
        """``[n]`` squared distances (over the class's scale); NaN where the label has no mean."""
        labels = np.asarray(labels)
        centred = self.comparable(features) - self.means[labels - 1]
        distance = np.einsum("nd,de,ne->n", centred, self.precision, centred)
        return distance if self.scales is None else distance / self.scales[labels - 1]

    def to_json(self) -> dict[str, Any]:
        out = {"channels": int(self.means.shape[1]), "classes": int(self.means.shape[0]),
               "means": _encode(self.means), "precision": _encode(self.precision)}
        return out if self.scales is None else {**out, "scales": _encode(self.scales)}

    @classmethod
    def from_json(cls, rule: Mapping[str, Any]) -> BodyRule:
        """The rule's arrays, decoded once per rule (``objreg detect`` asks for every image);
        ValueError when they do not decode to their stated shapes. A rule without ``scales``
        (fitted before 2026-12-20) has one threshold for all classes."""
        return _decoded(int(rule["classes"]), int(rule["channels"]), rule["means"], rule["precision"],
                        rule.get("scales"))


@functools.lru_cache(maxsize=8)
def _decoded(classes: int, channels: int, means: str, precision: str, scales: str | None) -> BodyRule:
    return BodyRule(_decode(means, (classes, channels)), _decode(precision, (channels, channels)),
                    None if scales is None else _decode(scales, (classes,)))


def class_scales(distances: np.ndarray, labels: np.ndarray, num_classes: int) -> np.ndarray:
    """``[K]``: each class's median of ``distances`` (held-out ones; NaN ignored), NaN for a
    class without any."""
    scales = np.full(num_classes, np.nan)
    for label in np.unique(labels):
        own = distances[(labels == label) & np.isfinite(distances)]
        if len(own):
            scales[label - 1] = float(np.median(own))
    return scales


def contiguous_folds(labels: np.ndarray, folds: int = 4) -> np.ndarray:
    """Fold of each item: per class, ``folds`` contiguous runs in the given order."""
    out = np.zeros(len(labels), dtype=int)
    for label in np.unique(labels):
        idx = np.nonzero(labels == label)[0]
        out[idx] = np.arange(len(idx)) * folds // len(idx)
    return out


def held_out_distances(features: np.ndarray, labels: np.ndarray, num_classes: int,
                       folds: int = 4) -> np.ndarray:
    """Each item's distance under a :class:`BodyRule` fitted on the other folds (NaN where its
    class had no item there)."""
    fold = contiguous_folds(labels, folds)
    out = np.full(len(labels), np.nan)
    for k in range(folds):
        held = fold == k
        if held.any() and (~held).sum() > 1:
            rule = BodyRule.fit(features[~held], labels[~held], num_classes)
            out[held] = rule.distances(features[held], labels[held])
    return out


def true_positives(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    *,
    score_threshold: float = 0.5,
    iou_threshold: float = 0.5,
) -> tuple[np.ndarray, np.ndarray]:
    """``(body_features [m, C], labels [m])`` of the detections scoring at least
    ``score_threshold`` that overlap a box of their own class, in the predictions' order."""
    features, labels = [], []
    for p, t in zip(predictions, targets, strict=True):
        if "body_features" not in p:
            continue
        keep = (p["scores"] >= score_threshold) & own_class_matches(p, t, iou_threshold)
        features.append(p["body_features"][keep].numpy())
        labels.append(p["labels"][keep].numpy())
    if not features:
        return np.zeros((0, 0)), np.zeros(0, dtype=np.int64)
    return np.concatenate(features).astype(np.float64), np.concatenate(labels).astype(np.int64)


def own_class_matches(prediction: Mapping[str, torch.Tensor], target: Mapping[str, torch.Tensor],
                      iou_threshold: float = 0.5) -> torch.Tensor:
    """``[n]`` bool per detection: does it overlap (IoU >= ``iou_threshold``) a box of its class."""
    boxes, labels = prediction["boxes"].float().reshape(-1, 4), prediction["labels"]
    gt_boxes, gt_labels = target["boxes"].float().reshape(-1, 4), target["labels"].reshape(-1)
    if len(boxes) == 0 or len(gt_boxes) == 0:
        return torch.zeros(len(boxes), dtype=torch.bool)
    same = labels.view(-1, 1) == gt_labels.view(1, -1)
    return ((box_iou(boxes, gt_boxes) >= iou_threshold) & same).any(dim=1)


def fit_body_rule(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    num_classes: int,
    fitted_on: str,
    *,
    quantile: float = 0.01,
    score_threshold: float = 0.5,
    iou_threshold: float = 0.5,
    per_class: bool = True,
) -> dict[str, Any] | None:
    """The body-distance rule (see the module doc) from the true positives among
    ``predictions`` (which carry ``body_features``); None with fewer than
    :data:`MIN_TRUE_POSITIVES` of them. ``per_class``: each class's distances are divided by
    its median held-out distance before the one threshold, a threshold per class."""
    features, labels = true_positives(predictions, targets, score_threshold=score_threshold,
                                      iou_threshold=iou_threshold)
    if len(labels) < MIN_TRUE_POSITIVES:
        return None
    held = held_out_distances(features, labels, num_classes)
    scales = class_scales(held, labels, num_classes) if per_class else None
    if scales is not None:
        held = held / scales[labels - 1]
    held = held[np.isfinite(held)]
    if not len(held):
        return None
    threshold = float(np.quantile(held, 1.0 - quantile))
    fitted = BodyRule.fit(features, labels, num_classes)
    return {"kind": BODY, **rejection_rule(threshold, quantile, len(labels), fitted_on),
            **BodyRule(fitted.means, fitted.precision, scales).to_json()}


def fit_rule(
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    num_classes: int,
    fitted_on: str,
    params: EvaluateParams,
) -> dict[str, Any] | None:
    """The rule ``params.unknown_rule`` names, at ``params.unknown_quantile``. A model without a
    body split (no ``body_features``) or with too few true positives for the body rule gets the
    ||F|| rule; None when it found no known object at all."""
    kwargs = {"quantile": params.unknown_quantile, "score_threshold": params.score_threshold,
              "iou_threshold": params.iou_threshold}
    if params.unknown_rule == BODY:
        rule = fit_body_rule(predictions, targets, num_classes, fitted_on, **kwargs,
                             per_class=params.unknown_per_class_threshold)
        if rule is not None:
            return rule
    return fit_rejection_rule(predictions, targets, fitted_on, **kwargs)


def extend_body_rule(
    rule: Mapping[str, Any],
    predictions: Sequence[Mapping[str, torch.Tensor]],
    targets: Sequence[Mapping[str, torch.Tensor]],
    num_classes: int,
    fitted_on: str,
    *,
    score_threshold: float = 0.5,
    iou_threshold: float = 0.5,
) -> dict[str, Any]:
    """A champion's body rule for its candidate with the same body (a registration that kept the
    body frozen): the old classes' means, scales, the covariance and the threshold stay, since
    their body maps are the same; each class the rule lacks gets the mean of its true positives
    among ``predictions`` (the judge's, so no extra forward pass), NaN when there are none, and
    (a rule with scales) the median of their held-out distances as its scale, or the old
    classes' median scale with fewer than :data:`MIN_TRUE_POSITIVES` of them."""
    body = BodyRule.from_json(rule)
    features, labels = true_positives(predictions, targets, score_threshold=score_threshold,
                                      iou_threshold=iou_threshold)
    features = body.comparable(features)
    means = np.full((num_classes, body.means.shape[1]), np.nan)
    means[: len(body.means)] = body.means
    scales = None if body.scales is None else np.full(num_classes, np.nan)
    if scales is not None:
        scales[: len(body.scales)] = body.scales
    added = 0
    for label in range(len(body.means) + 1, num_classes + 1):
        own = labels == label
        if own.any():
            means[label - 1] = features[own].mean(axis=0)
            added += int(own.sum())
        if scales is not None:
            scales[label - 1] = _new_class_scale(features[own], body)
    return {**rule, **BodyRule(means, body.precision, scales).to_json(),
            "true_positives": int(rule["true_positives"]) + added,
            "fitted_on": f"{rule['fitted_on']}; new classes: {added} true positives on {fitted_on}"}


def _new_class_scale(features: np.ndarray, body: BodyRule) -> float:
    """A new class's scale: the median distance of its true positives, each to the mean of the
    other folds (under the champion's covariance); the old classes' median scale when it has
    too few of them."""
    if len(features) < MIN_TRUE_POSITIVES:
        return float(np.nanmedian(body.scales))
    one_class = np.ones(len(features), dtype=np.int64)
    fold = contiguous_folds(one_class)
    held = np.full(len(features), np.nan)
    for k in np.unique(fold):
        rest = BodyRule(features[fold != k].mean(axis=0, keepdims=True), body.precision)
        held[fold == k] = rest.distances(features[fold == k], one_class[fold == k])
    return float(np.median(held))


def unknown_mask(prediction: Mapping[str, Any], rule: Mapping[str, Any] | None) -> torch.Tensor:
    """``[n]`` bool: the detections ``rule`` calls unknown (none without a rule or the features
    it needs)."""
    n = len(prediction["scores"])
    if rule is None:
        return torch.zeros(n, dtype=torch.bool)
    if rule.get("kind", NORM) == NORM:
        if "feature_norm" not in prediction:
            return torch.zeros(n, dtype=torch.bool)
        return prediction["feature_norm"] < rule["threshold"]
    if "body_features" not in prediction or n == 0:
        return torch.zeros(n, dtype=torch.bool)
    body = BodyRule.from_json(rule)
    labels = prediction["labels"].numpy()
    known = (labels >= 1) & (labels <= len(body.means))
    distance = np.full(n, np.nan)
    if known.any():
        distance[known] = body.distances(prediction["body_features"].numpy()[known], labels[known])
    return torch.from_numpy(np.nan_to_num(distance, nan=-1.0) > rule["threshold"])


def edge_prediction(detections: Any, min_score: float = 0.0) -> dict[str, torch.Tensor]:
    """The edge runtime's ``Detections`` (``ml.edge.runtime``) scoring at least ``min_score``, as
    a prediction of tensors that :func:`label_unknowns` and the COCO writer take."""
    d = detections
    keep = d.scores >= min_score
    fields = (("boxes", d.boxes), ("labels", d.labels), ("scores", d.scores),
              ("feature_norm", d.feature_norms), ("proposal_index", d.roi_index),
              ("body_features", d.body_features))
    return {key: torch.from_numpy(value[keep]) for key, value in fields if value is not None}


def rule_facts(rule: Mapping[str, Any] | None) -> dict[str, Any] | None:
    """``rule`` without its arrays (the body rule's means and precision), for summaries."""
    return None if rule is None else {k: v for k, v in rule.items()
                                      if k not in ("means", "precision", "scales")}


def describe_rule(rule: Mapping[str, Any]) -> str:
    """The rule in a few words, for the console: which score, above or below what."""
    if rule.get("kind", NORM) == NORM:
        return f"‖F‖ < {rule['threshold']:.3g}"
    if "scales" in rule:
        return f"body distance > {rule['threshold']:.3g} × its class's median"
    return f"body distance > {rule['threshold']:.3g}"


class RuleFitImages(TypedDict, total=False):
    """Which pictures the rule is fitted on (:func:`rule_fit_predictions`' keywords)."""

    split: str
    max_images: int
    group_transforms: Mapping[str, Callable] | None


def fit_unknown_rejection(model: nn.Module, manifest: pd.DataFrame, data_root: str | Path,
                          params: EvaluateParams, **images: Unpack[RuleFitImages]) -> dict[str, Any] | None:
    """Fit the rule (:func:`fit_rule`) on :func:`rule_fit_predictions` (``images``: its
    keywords); None when the model finds no known object there."""
    fitted = rule_fit_predictions(model, manifest, data_root, params, **images)
    if fitted is None:
        return None
    predictions, targets, fitted_on = fitted
    return fit_rule(predictions, targets, len(model.classes), fitted_on, params)


def rule_fit_predictions(
    model: nn.Module,
    manifest: pd.DataFrame,
    data_root: str | Path,
    params: EvaluateParams,
    *,
    split: str = "train",
    max_images: int = 600,
    group_transforms: Mapping[str, Callable] | None = None,
) -> tuple[list[dict[str, torch.Tensor]], list[dict[str, torch.Tensor]], str] | None:
    """``(predictions, targets, what they are)`` the rule is fitted on: ``model`` on up to
    ``max_images`` images of ``split`` holding known objects (spread evenly over the manifest,
    so every class is seen); None without such images. 600: the body rule's 320-channel
    covariance from 120 images (123 true positives) called 41 of 239 known ETH-80 detections
    unknown, from 600 one (its 1 %). ``group_transforms`` (record group -> transform, as
    :class:`DetectionDataset` takes them): e.g. the scenes base training composed
    (:func:`ml.engine.runner.training_scenes`), so that the rule also knows what a known
    object among other things looks like to the body."""
    rows = manifest[(manifest["split"] == split) & (manifest["role"] == "known")]
    records = image_records(rows, list(model.classes))
    if not records:
        return None
    dataset = DetectionDataset(evenly_spaced(records, max_images), data_root,
                               group_transforms=group_transforms)
    predictions, targets = predict_with_features(model, dataset, batch_size=params.batch_size)
    scenes = " (some composed into scenes)" if group_transforms else ""
    return predictions, targets, f"{len(dataset)} {split} images{scenes}"


def label_unknowns(prediction: Mapping[str, Any], rule: Mapping[str, Any] | None, mode: str,
                   *, iou_threshold: float = 0.5) -> dict[str, Any]:
    """One image's detections under ``rule`` (a fitted rule; ``{"threshold": t}`` is the ||F||
    rule at ``t``): ``off`` (or no rule) leaves them; ``drop`` removes what the rule calls
    unknown (:func:`unknown_mask`); ``report`` keeps them, marked in ``unknown`` ``[n]`` bool,
    after a class-agnostic NMS among them (``torchvision.ops.nms`` at ``iou_threshold``): the
    class detections one unknown object gave are reported once, as their highest-scoring one."""
    if mode not in UNKNOWN_MODES:
        raise ValueError(f"unknown mode {mode!r}: one of {', '.join(UNKNOWN_MODES)}")
    n = len(prediction["scores"])
    if mode == "off" or rule is None:
        return {**prediction, "unknown": torch.zeros(n, dtype=torch.bool)}
    below = unknown_mask(prediction, rule)
    if mode == "drop":
        return {**_select(prediction, ~below), "unknown": torch.zeros(int((~below).sum()), dtype=torch.bool)}
    weak = torch.nonzero(below).flatten()
    kept = weak[nms(prediction["boxes"][weak].float(), prediction["scores"][weak].float(), iou_threshold)]
    keep = ~below
    keep[kept] = True
    return {**_select(prediction, keep), "unknown": below[keep]}


def report_unknowns(prediction: Mapping[str, Any], rule: Mapping[str, Any] | None) -> dict[str, Any]:
    """:func:`label_unknowns` in ``report`` mode with a model's fitted ``rule`` (its
    ``unknown_rejection``; None: nothing is marked), as the detections sheets draw them."""
    return label_unknowns(prediction, rule, "report")


def predict_reporting_unknowns(model, paths: Sequence[Path], score_threshold: float) -> list[dict[str, Any]]:
    """``model``'s detections on ``paths`` at ``score_threshold``, those below its fitted unknown
    rule (``model.unknown_rejection``) reported as category ``unknown`` (:func:`report_unknowns`)."""
    from ml.evaluation import predict

    return [report_unknowns(p, model.unknown_rejection) for p in predict(model, paths, score_threshold)]
