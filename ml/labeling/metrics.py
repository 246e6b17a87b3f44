"""Box quality of a labelling against true boxes: IoU per image, mean IoU, share >= 0.8, CorLoc."""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ml.labeling.types import Box, LabelResult


def iou(a: Box | None, b: Box | None) -> float:
    """Intersection over union of two boxes (x2/y2 exclusive); 0.0 when either is None."""
    if a is None or b is None:
        return 0.0
    iw = min(a[2], b[2]) - max(a[0], b[0])
    ih = min(a[3], b[3]) - max(a[1], b[1])
    if iw <= 0 or ih <= 0:
        return 0.0
    inter = float(iw * ih)
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


@dataclass(frozen=True)
class BoxQuality:
    """Summary of per-image IoUs."""

    n: int
    mean_iou: float
    share_iou_08: float  # share of images with IoU >= 0.8
    corloc: float  # share with IoU >= 0.5 (correct localisation)

    def as_dict(self) -> dict[str, float]:
        return {"n": self.n, "mean_iou": self.mean_iou, "share_iou_0.8": self.share_iou_08,
                "corloc": self.corloc}


def summarise(ious: Sequence[float]) -> BoxQuality:
    """Mean IoU, share >= 0.8 and CorLoc of ``ious`` (a missing box counts as IoU 0)."""
    values = np.asarray(list(ious), dtype=np.float64)
    if values.size == 0:
        return BoxQuality(0, float("nan"), float("nan"), float("nan"))
    return BoxQuality(
        n=int(values.size),
        mean_iou=float(values.mean()),
        share_iou_08=float((values >= 0.8).mean()),
        corloc=float((values >= 0.5).mean()),
    )


def box_quality(
    results: Sequence[LabelResult], truth: Mapping[str, Box], *, raw: bool = False
) -> BoxQuality:
    """Quality of ``results`` against ``truth`` (keyed by the image path as a string, or its
    file name); ``raw``: judge the best raw candidate, i.e. without post-processing."""
    ious = []
    for r in results:
        key = str(r.image) if str(r.image) in truth else Path(r.image).name
        if key not in truth:
            raise KeyError(f"no true box for {r.image}")
        ious.append(iou(r.raw_box if raw else r.box, truth[key]))
    return summarise(ious)
