"""The contact sheet: written, of the promised size, green for accepted and red for flagged."""

from pathlib import Path

import cv2
import numpy as np
import pytest

from ml.labeling import LabelResult, contact_sheet, sheet_size
from ml.labeling.sheet import GREEN, RED


def _results(tmp_path: Path, n: int) -> list[LabelResult]:
    out = []
    for i in range(n):
        path = tmp_path / f"img_{i}.png"
        cv2.imwrite(str(path), np.full((90, 120, 3), 200, np.uint8))
        flags = ("touches_border",) if i == 1 else ()
        out.append(LabelResult(path, (20, 20, 80, 70), 0.9, ((20, 20, 80, 70),), flags, 120, 90))
    return out


@pytest.mark.parametrize("suffix", [".png", ".jpg"])
def test_sheet_is_written_with_the_right_size(tmp_path, suffix):
    results = _results(tmp_path, 5)
    path = contact_sheet(results, tmp_path / f"sheet{suffix}", columns=3, thumb=100)
    image = cv2.imread(str(path))
    assert image is not None
    assert (image.shape[1], image.shape[0]) == sheet_size(5, columns=3, thumb=100)


def test_boxes_are_green_when_accepted_and_red_when_flagged(tmp_path):
    results = _results(tmp_path, 2)
    image = cv2.imread(str(contact_sheet(results, tmp_path / "s.png", columns=2, thumb=120)))
    w = image.shape[1] // 2
    left, right = image[:, :w].reshape(-1, 3), image[:, w:].reshape(-1, 3)
    assert (left == GREEN).all(axis=1).sum() > 100 and (left == RED).all(axis=1).sum() == 0
    assert (right == RED).all(axis=1).sum() > 100


def test_sheet_refuses_nothing_or_an_odd_suffix(tmp_path):
    with pytest.raises(ValueError):
        contact_sheet([], tmp_path / "s.png")
    with pytest.raises(ValueError):
        contact_sheet(_results(tmp_path, 1), tmp_path / "s.gif")
