"""Mixed captures: the new object photographed beside known objects, or as several copies.

The labelers box one object a view. When a view's candidates fall into separate groups, the
view is flagged ``several_objects`` and kept out of training (:mod:`ml.labeling.quality`). With
the champion's detections on that view, it can be resolved instead (the paper's second
limitation). Each group of candidates is boxed on its own, as a lone object would be (merge,
slack, clip), and then:

* a group the champion detects as one of its classes (a detection at
  ``label.mixed_known_score`` or more, IoU >= ``label.mixed_known_iou``) is that known object,
  labelled as the champion's class;
* a group to which it gives no known class ``label.mixed_new_max_score`` or more is a copy of
  the new object (unless lighter than ``label.several_min_rel`` of the heaviest: noise, as the
  labeler took it);
* a group in between (the champion half knows it), or one holding a known object without being
  it (objects touching), leaves the view flagged.

A view in which the champion recognises every group keeps its flag too: the new object is then
either not in it or taken for a known one. So does a view with more new boxes than the
session's other views show copies: the object fell into pieces there (:func:`resolve_session`).

A known object the champion scores under ``mixed_new_max_score`` is taken for a copy of the
new object (``benchmarks.mixed_captures`` measures how often).

Formats: boxes ``(x1, y1, x2, y2)`` integer pixels (x2/y2 exclusive); detections as
:func:`ml.evaluation.predict` returns them (``boxes`` ``[n, 4]``, ``scores`` ``[n]``,
``class_names``).
"""

from __future__ import annotations

import statistics
from collections.abc import Mapping, Sequence
from dataclasses import replace
from typing import Any

import torch
from torch import nn
from torchvision.ops import box_iou

from ml.config import LabelParams
from ml.evaluation import predict
from ml.labeling.postprocess import add_slack, clip, clusters, union
from ml.labeling.quality import session_flags
from ml.labeling.types import AREA_OUTLIER, LOW_CONFIDENCE, SEVERAL_OBJECTS, Box, LabelResult


def object_groups(result: LabelResult, params: LabelParams) -> list[tuple[Box, float, bool]]:
    """``(box, weight, whole)`` of the separate objects among ``result``'s candidates, heaviest
    first: each group of candidates (closer than ``cluster_gap_px``), merged, slack added,
    clipped; weight: the candidates' scores (for the mask labelers their share of the
    foreground) or their count; ``whole`` when it weighs ``several_min_rel`` of the heaviest (a
    lighter one may be a thin known object, or noise)."""
    raw = list(result.raw_boxes)
    if not raw:
        return []
    scores = result.raw_scores if len(result.raw_scores) == len(raw) else (1.0,) * len(raw)
    groups = sorted(((sum(scores[i] for i in g), union([raw[i] for i in g]))
                     for g in clusters(raw, params.cluster_gap_px)), key=lambda wb: -wb[0])
    heaviest = groups[0][0]
    boxes = []
    for weight, box in groups:
        finished = clip(add_slack(box, params.slack_px, params.slack_pct), result.width, result.height)
        if finished is not None:
            boxes.append((finished, weight, weight >= params.several_min_rel * heaviest))
    return boxes


def _confident(detections: Mapping[str, Any],
               min_score: float) -> tuple[torch.Tensor, torch.Tensor, list[str]]:
    """The boxes, scores and class names of ``detections`` at ``min_score`` or more."""
    scores = torch.as_tensor(detections["scores"], dtype=torch.float32)
    keep = torch.nonzero(scores >= min_score).flatten()
    boxes = torch.as_tensor(detections["boxes"], dtype=torch.float32).reshape(-1, 4)[keep]
    return boxes, scores[keep], [str(detections["class_names"][int(i)]) for i in keep]


def known_class(box: Box, detections: Mapping[str, Any], min_score: float, min_iou: float) -> str | None:
    """The champion's class for the object in ``box``: its best-scoring detection at
    ``min_score`` or more whose box overlaps ``box`` by IoU ``min_iou``; None when none does."""
    boxes, scores, names = _confident(detections, min_score)
    if len(scores) == 0:
        return None
    ious = box_iou(torch.tensor([box], dtype=torch.float32), boxes)[0]
    hits = torch.nonzero(ious >= min_iou).flatten()
    return None if len(hits) == 0 else names[int(hits[torch.argmax(scores[hits])])]


def holds_known(box: Box, detections: Mapping[str, Any], min_score: float, share: float = 0.7) -> bool:
    """Whether a confident detection lies mostly (``share`` of its area) inside ``box``: a group
    that holds a known object without being it is objects touching, not one new object."""
    boxes, _, _ = _confident(detections, min_score)
    if len(boxes) == 0:
        return False
    x1, y1, x2, y2 = box
    inner_w = (boxes[:, 2].clamp(max=x2) - boxes[:, 0].clamp(min=x1)).clamp(min=0)
    inner_h = (boxes[:, 3].clamp(max=y2) - boxes[:, 1].clamp(min=y1)).clamp(min=0)
    area = ((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])).clamp(min=1e-6)
    return bool((inner_w * inner_h / area >= share).any())


def resolve_mixed(result: LabelResult, detections: Mapping[str, Any], params: LabelParams) -> LabelResult:
    """``result`` (flagged ``several_objects``) resolved with the champion's ``detections`` on
    its image: the new object's boxes in ``box`` / ``extra_boxes``, the recognised known ones
    in ``known_objects``, the flag dropped and the confidence now the share of the foreground
    in the objects so found (``low_confidence`` by ``min_confidence`` again). Unchanged when it
    is not flagged so, when the champion recognises every object in it, or when a group holds a
    known object without being it (objects touching; see the module doc)."""
    if SEVERAL_OBJECTS not in result.flags:
        return result
    new, known, weight = [], [], 0.0
    for box, w, whole in object_groups(result, params):
        name = known_class(box, detections, params.mixed_known_score, params.mixed_known_iou)
        if name is not None:
            known.append((box, name))
        elif not whole:
            continue  # noise, as the labeler took it
        elif (holds_known(box, detections, params.mixed_known_score)
              or known_class(box, detections, params.mixed_new_max_score, params.mixed_known_iou)):
            return result  # objects touching, or one the champion half knows: unsure
        else:
            new.append(box)
        weight += w
    if not new:
        return result
    total = sum(result.raw_scores) if len(result.raw_scores) == len(result.raw_boxes) else 0.0
    confidence = min(1.0, weight / total) if total > 0 else result.confidence
    flags = tuple(f for f in result.flags if f not in (SEVERAL_OBJECTS, LOW_CONFIDENCE))
    if confidence < params.min_confidence:
        flags = (*flags, LOW_CONFIDENCE)
    return replace(result, box=new[0], extra_boxes=tuple(new[1:]), known_objects=tuple(known),
                   confidence=confidence, flags=flags)


def resolve_session(results: Sequence[LabelResult], detections: Sequence[Mapping[str, Any] | None],
                    params: LabelParams) -> list[LabelResult]:
    """A session's views with the ``several_objects`` ones resolved (:func:`resolve_mixed`, with
    ``detections`` parallel to ``results``; None where the champion did not look), kept only
    where they show as many copies of the new object as the session's views do (the median
    count over its trusted views). Two new boxes in one view of a session that shows one object
    are pieces of it, or something the champion does not know, not a second copy: that view
    keeps its flag."""
    tentative = [r if d is None else resolve_mixed(r, d, params)
                 for r, d in zip(results, detections, strict=True)]
    counts = [len(t.boxes) for t in tentative if t.box is not None and SEVERAL_OBJECTS not in t.flags]
    copies = statistics.median_low(counts) if counts else 1
    kept = [t if t is r or len(t.boxes) == copies else r for t, r in zip(tentative, results, strict=True)]
    # the area check again, on the boxes now drawn (the labeler's ran on merged groups)
    cleared = [replace(r, flags=tuple(f for f in r.flags if f != AREA_OUTLIER)) for r in kept]
    return session_flags(cleared, params.area_outlier_factor)


def resolve_with_champion(results: Sequence[LabelResult], champion: nn.Module,
                          params: LabelParams) -> tuple[list[LabelResult], int]:
    """``results`` (one session's views) with those flagged ``several_objects`` resolved by
    ``champion``'s detections on them (:func:`resolve_session`); and how many were resolved.
    The champion runs only on the views so flagged."""
    flagged = [i for i, r in enumerate(results) if SEVERAL_OBJECTS in r.flags]
    if not flagged:
        return list(results), 0
    found = predict(champion, [results[i].image for i in flagged],
                    min(params.mixed_known_score, params.mixed_new_max_score))
    detections: list[Mapping[str, Any] | None] = [None] * len(results)
    for i, d in zip(flagged, found, strict=True):
        detections[i] = d
    out = resolve_session(results, detections, params)
    return out, sum(SEVERAL_OBJECTS not in out[i].flags for i in flagged)
