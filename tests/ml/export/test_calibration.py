"""INT8 calibration pictures: spread over the data version, the camera's size only."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from ml.export.calibration import calibration_images


def _write(root, name: str, height: int, width: int, value: int) -> str:
    image = np.full((height, width, 3), value, np.uint8)
    image[: height // 2, :, 2] = 255 - value  # not one colour: red top half (BGR on disk)
    cv2.imwrite(str(root / name), image)
    return name


@pytest.fixture
def version(tmp_path):
    rows = [{"image": _write(tmp_path, f"train{i:02d}.png", 24, 32, 10 * i), "split": "train"}
            for i in range(12)]
    # another size, 4th in sorted order: among the picks, then left out
    rows.append({"image": _write(tmp_path, "train02z.png", 32, 32, 200), "split": "train"})
    rows += [{"image": _write(tmp_path, f"test{i}.png", 24, 32, 5), "split": "test"} for i in range(3)]
    return pd.DataFrame(rows), tmp_path


def test_calibration_spreads_over_the_split_and_keeps_the_cameras_size(version):
    manifest, root = version
    images = calibration_images(manifest, root, 4)
    assert [im.shape for im in images] == [(24, 32, 3)] * 3
    greens = [int(im[-1, 0, 1]) for im in images]  # the written value, read back as RGB
    assert greens == [0, 50, 80]  # every third of the 13 sorted train images, but train02z
    assert images[0][0, 0].tolist() == [255, 0, 0]  # RGB order: the red top half


def test_a_split_without_images_is_an_error_naming_it(version):
    manifest, root = version
    with pytest.raises(ValueError, match="the manifest has no 'val' images"):
        calibration_images(manifest, root, 4, split="val")
