"""The classical labeler the paper tried first: colour conversion, an automatic threshold
(scikit-image ``threshold_local``, or Otsu), ``cv2.morphologyEx``, largest component -> box.

The feature thresholded is each pixel's distance to the dominant background colour (the
median of the image border): in ``grey`` space the grey-level difference, in ``colour`` space
the CIE-Lab distance. ``auto`` uses Lab, which works on white paper and on a coloured
background (ETH-80's blue cloth) alike. A shadow is far from the paper's brightness, so this
method takes shadows for object: the weakness the paper reports.
"""

from __future__ import annotations

import cv2
import numpy as np
from skimage.filters import threshold_local, threshold_otsu

from ml.labeling.base import BaseLabeler
from ml.labeling.masks import clean, proposal_from_mask, to_work, work_scale
from ml.labeling.types import Proposal

_BORDER_FRAC = 0.04


def _border_pixels(image: np.ndarray) -> np.ndarray:
    h, w = image.shape[:2]
    b = max(1, round(_BORDER_FRAC * min(h, w)))
    tail = image.shape[2:]
    parts = [image[:b], image[-b:], image[:, :b], image[:, -b:]]
    return np.concatenate([part.reshape(-1, *tail) for part in parts], axis=0)


def distance_map(image: np.ndarray, space: str) -> np.ndarray:
    """float32 distance of every pixel of BGR uint8 ``image`` to the border's median colour."""
    if space == "grey":
        grey = cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(np.float32)
        return np.abs(grey - np.median(_border_pixels(grey)))
    lab = cv2.cvtColor(image.astype(np.float32) / 255.0, cv2.COLOR_BGR2Lab)
    background = np.median(_border_pixels(lab), axis=0).astype(np.float32)
    # Lab L is 0-100 and a/b about +-100: scale to roughly grey levels.
    return np.linalg.norm(lab - background, axis=2) * np.float32(2.55)


class ClassicalLabeler(BaseLabeler):
    """Threshold + morphology + largest component (the paper's first attempt; the baseline)."""

    name = "classical"

    def propose(self, image: np.ndarray, reference: np.ndarray | None = None) -> Proposal:
        p = self.params
        h, w = image.shape[:2]
        scale = work_scale(w, h, p.work_size)
        small = to_work(image, scale)
        space = "colour" if p.classical_space == "auto" else p.classical_space
        dist = cv2.GaussianBlur(distance_map(small, space), (0, 0), 1.0)
        if p.classical_threshold == "otsu":
            level = threshold_otsu(dist) if float(dist.max()) > float(dist.min()) else np.inf
            mask = dist > max(level, p.min_contrast)
        else:
            block = min(p.threshold_block_size, 2 * (min(small.shape[:2]) // 2) - 1)
            local = threshold_local(dist, block_size=max(3, block), offset=p.threshold_offset)
            mask = (dist > local) & (dist > p.min_contrast)
        return proposal_from_mask(clean(mask, p.morph_open_px, p.morph_close_px), scale, w, h, p)
