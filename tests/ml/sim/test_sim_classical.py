"""The simulated cell is hard for classical labelling (the paper's observation), but only
because of its lighting: with flat light the same baseline is nearly perfect."""

from __future__ import annotations

import cv2
import numpy as np
from conftest import plain, tiny

from ml.sim import capture_session
from ml.sim.compose import box_iou


def otsu_box(image: np.ndarray) -> tuple[int, int, int, int]:
    """Otsu on grey + opening/closing, the largest dark component's box."""
    grey = cv2.GaussianBlur(cv2.cvtColor(image, cv2.COLOR_BGR2GRAY), (3, 3), 0)
    _, mask = cv2.threshold(grey, 0, 255, cv2.THRESH_BINARY_INV + cv2.THRESH_OTSU)
    mask = cv2.morphologyEx(mask, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8))
    mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, np.ones((5, 5), np.uint8))
    n, _, stats, _ = cv2.connectedComponentsWithStats(mask)
    if n < 2:
        return (0, 0, 1, 1)
    x, y, w, h = stats[1 + int(np.argmax(stats[1:, cv2.CC_STAT_AREA])), :4]
    return (x, y, x + w, y + h)


def mean_otsu_iou(tmp_path, sim) -> float:
    scores = []
    for i, kind in enumerate(["apple", "lemon", "banana", "lime", "orange"]):
        s = capture_session(tmp_path / kind, kind, sim, seed=i, views_per_side=2)
        for row in s.ground_truth().itertuples():
            image = cv2.imread(str(s.root / row.file))
            scores.append(box_iou(otsu_box(image), (row.x1, row.y1, row.x2, row.y2)))
    return float(np.mean(scores))


def test_otsu_struggles_with_the_cell_lighting(tmp_path):
    assert mean_otsu_iou(tmp_path / "lit", tiny()) < 0.8


def test_otsu_is_fine_under_flat_light(tmp_path):
    assert mean_otsu_iou(tmp_path / "flat", plain()) > 0.85
