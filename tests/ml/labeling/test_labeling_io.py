"""Which files of a folder are pictures to label."""

import cv2
import numpy as np

from ml.labeling import find_images


def test_find_images_skips_masks_reference_and_sheets(tmp_path):
    img = np.zeros((8, 8, 3), np.uint8)
    for rel in ["a.jpg", "front/b.png", "masks/a.png", "empty.png", "boxes_contact_sheet.jpg"]:
        (tmp_path / rel).parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(tmp_path / rel), img)
    assert [p.relative_to(tmp_path).as_posix() for p in find_images(tmp_path)] == [
        "a.jpg", "front/b.png"]
