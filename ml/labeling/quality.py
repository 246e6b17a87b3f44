"""Quality control of automatic labels: flags per image, and the split into accepted / flagged.

Flags (constants in :mod:`ml.labeling.types`):

* ``no_object``: the labeler found nothing.
* ``several_objects``: its candidates form disjoint groups (more than ``cluster_gap_px`` apart)
  and a second group weighs at least ``several_min_rel`` of the first (weight: the sum of the
  candidates' scores, i.e. foreground share for the mask labelers, detection score for the
  learned one): a single-object capture should not, so something else is in the picture (or
  the object fell apart into pieces).
* ``touches_border``: the merged box (before slack) is within ``border_margin_px`` of the image
  edge: the object is probably cut off.
* ``low_confidence``: confidence below ``min_confidence``.
* ``area_outlier``: the box area is more than ``area_outlier_factor`` times the session's
  median, or less than its 1/factor (needs at least 3 boxes in the session).

Flagged images never enter training silently: callers keep them out (and list them) unless a
person accepts them.
"""

from __future__ import annotations

import statistics
from collections.abc import Sequence
from dataclasses import replace

from ml.config import LabelParams
from ml.labeling.postprocess import clusters, merge
from ml.labeling.types import (
    AREA_OUTLIER,
    LOW_CONFIDENCE,
    NO_OBJECT,
    SEVERAL_OBJECTS,
    TOUCHES_BORDER,
    Box,
    LabelResult,
)

_MIN_SESSION_BOXES = 3


def touches_border(box: Box, width: int, height: int, margin: int) -> bool:
    """True when ``box`` comes within ``margin`` pixels of an image edge."""
    return box[0] <= margin or box[1] <= margin or box[2] >= width - margin or (
        box[3] >= height - margin
    )


def several_objects(
    raw_boxes: Sequence[Box], scores: Sequence[float] | None, gap: int, min_rel: float
) -> bool:
    """True when the candidates form another cluster weighing ``min_rel`` of the first."""
    groups = clusters(raw_boxes, gap)
    if len(groups) < 2:
        return False
    weights = list(scores) if scores is not None and len(scores) == len(raw_boxes) else None
    if weights is None:
        weights = [1.0] * len(raw_boxes)
    mass = [sum(weights[i] for i in g) for g in groups]
    return any(m >= min_rel * mass[0] for m in mass[1:])


def image_flags(
    raw_boxes: Sequence[Box],
    confidence: float,
    width: int,
    height: int,
    params: LabelParams,
    scores: Sequence[float] | None = None,
) -> tuple[str, ...]:
    """The per-image flags for one image's candidates (best first, with their ``scores``;
    None: equal) and confidence."""
    if not raw_boxes:
        return (NO_OBJECT,)
    flags: list[str] = []
    if several_objects(raw_boxes, scores, params.cluster_gap_px, params.several_min_rel):
        flags.append(SEVERAL_OBJECTS)
    merged = merge(raw_boxes, params.merge, params.cluster_gap_px)
    if merged is not None and touches_border(merged, width, height, params.border_margin_px):
        flags.append(TOUCHES_BORDER)
    if confidence < params.min_confidence:
        flags.append(LOW_CONFIDENCE)
    return tuple(flags)


def _area(box: Box) -> int:
    return (box[2] - box[0]) * (box[3] - box[1])


def session_flags(results: Sequence[LabelResult], factor: float) -> list[LabelResult]:
    """``results`` with ``area_outlier`` added where the box area is far from the median."""
    areas = [_area(r.box) for r in results if r.box is not None]
    if len(areas) < _MIN_SESSION_BOXES:
        return list(results)
    median = statistics.median(areas)
    out = []
    for r in results:
        if r.box is not None and median > 0:
            area = _area(r.box)
            if (area > factor * median or area * factor < median) and AREA_OUTLIER not in r.flags:
                r = replace(r, flags=(*r.flags, AREA_OUTLIER))
        out.append(r)
    return out


def split_flagged(
    results: Sequence[LabelResult],
) -> tuple[list[LabelResult], list[LabelResult]]:
    """``(accepted, flagged)``: results without any flag, and the others (order kept)."""
    accepted = [r for r in results if not r.flags]
    flagged = [r for r in results if r.flags]
    return accepted, flagged
