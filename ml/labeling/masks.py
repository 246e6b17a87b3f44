"""Foreground mask -> candidate boxes, shared by the mask labelers (classical, background).

Masks are computed at a reduced working size (``LabelParams.work_size``, the long side) for
speed; boxes are scaled back to the image's pixels.
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ml.config import LabelParams
from ml.labeling.postprocess import clusters
from ml.labeling.types import Box, Proposal


def work_scale(width: int, height: int, work_size: int) -> float:
    """Factor from image to working pixels (<= 1: never upscaled)."""
    return min(1.0, work_size / float(max(width, height)))


def to_work(image: np.ndarray, scale: float) -> np.ndarray:
    """``image`` resized by ``scale`` (area interpolation), unchanged when ``scale`` is 1."""
    if scale >= 1.0:
        return image
    h, w = image.shape[:2]
    size = (max(1, round(w * scale)), max(1, round(h * scale)))
    return cv2.resize(image, size, interpolation=cv2.INTER_AREA)


def clean(mask: np.ndarray, open_px: int, close_px: int) -> np.ndarray:
    """``cv2.morphologyEx`` opening (drops speckle; 1 = none) then closing (joins fragments),
    uint8 0/1."""
    mask = mask.astype(np.uint8)
    if open_px > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (open_px, open_px))
        mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, kernel)
    if close_px > 1:
        kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (close_px, close_px))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
    return mask


def proposal_from_mask(
    mask: np.ndarray,
    scale: float,
    width: int,
    height: int,
    params: LabelParams,
    offset: tuple[int, int] = (0, 0),
) -> Proposal:
    """Connected components of ``mask`` (working pixels) as candidate boxes in image pixels.

    Components smaller than ``min_component_frac`` of the image or ``min_component_rel`` of the
    largest are noise. Boxes come largest first; a box's score is its share of the foreground.
    ``mask`` may be a crop of the (scaled) image whose top-left corner is ``offset`` (image
    pixels). Confidence: the share of all foreground pixels (noise included) that lies in the
    largest component's cluster, i.e. 1.0 for one clean blob, lower when the mask is fragmented.
    """
    count, _, stats, _ = cv2.connectedComponentsWithStats(mask.astype(np.uint8), connectivity=8)
    if count <= 1:
        return Proposal((), (), 0.0)
    stats = stats[1:]
    areas = stats[:, cv2.CC_STAT_AREA].astype(np.int64)
    total = float(areas.sum())
    image_area = width * height * scale * scale
    floor = max(params.min_component_frac * image_area, params.min_component_rel * areas.max(), 1)
    keep = [int(i) for i in np.argsort(-areas, kind="stable") if areas[i] >= floor]
    if not keep:
        return Proposal((), (), 0.0)
    inv = 1.0 / scale
    ox, oy = offset
    boxes: list[Box] = []
    for i in keep:
        x, y, w, h = (int(v) for v in stats[i, :4])
        boxes.append(
            (
                max(0, ox + math.floor(x * inv)),
                max(0, oy + math.floor(y * inv)),
                min(width, ox + math.ceil((x + w) * inv)),
                min(height, oy + math.ceil((y + h) * inv)),
            )
        )
    scores = tuple(float(areas[i]) / total for i in keep)
    gap = math.ceil(params.cluster_gap_px)
    best = clusters(boxes, gap)[0]
    confidence = float(sum(areas[keep[i]] for i in best)) / total
    return Proposal(tuple(boxes), scores, min(1.0, confidence))
