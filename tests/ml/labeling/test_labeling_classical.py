"""The classical labeler (threshold + morphology + largest component)."""

import cv2
import numpy as np
import pytest

from ml.config import LabelParams
from ml.labeling import ClassicalLabeler, iou
from ml.labeling.classical import distance_map

W, H = 200, 150
BOX = (50, 40, 130, 110)


def _image(background, colour, speckle=False):
    img = np.zeros((H, W, 3), np.uint8)
    img[:] = background
    x1, y1, x2, y2 = BOX
    cv2.ellipse(img, ((x1 + x2) // 2, (y1 + y2) // 2), ((x2 - x1) // 2, (y2 - y1) // 2), 0, 0,
                360, colour, -1)
    if speckle:  # a few isolated noise pixels: too small to be a component
        rng = np.random.default_rng(0)
        for y, x in zip(rng.integers(0, H, 12), rng.integers(0, W, 12), strict=True):
            img[y, x] = colour
    return img


@pytest.mark.parametrize("threshold", ["local", "otsu"])
@pytest.mark.parametrize("background", [(235, 238, 240), (150, 60, 40)], ids=["white", "blue"])
def test_finds_the_object_on_white_paper_and_on_blue_cloth(tmp_path, threshold, background):
    path = tmp_path / "x.png"
    cv2.imwrite(str(path), _image(background, (30, 160, 220), speckle=True))
    result = ClassicalLabeler(LabelParams(classical_threshold=threshold)).label([path])[0]
    # the ellipse's bounding box (cv2 draws x1..x2 inclusive)
    assert iou(result.box, (BOX[0], BOX[1], BOX[2] + 1, BOX[3] + 1)) > 0.9, result


def test_distance_to_the_backdrop_colour():
    img = _image((150, 60, 40), (150, 60, 40))  # object the colour of the backdrop
    assert float(distance_map(img, "colour").max()) < 1.0
    assert float(distance_map(_image((200, 200, 200), (100, 100, 100)), "grey").max()) == 100.0


def test_blank_image_has_no_object(tmp_path):
    path = tmp_path / "blank.png"
    cv2.imwrite(str(path), np.full((H, W, 3), 230, np.uint8))
    result = ClassicalLabeler().label([path])[0]
    assert result.box is None and result.flags == ("no_object",)
