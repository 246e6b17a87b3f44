import cv2
import numpy as np
import pandas as pd
import pytest

from ml.learn.scene_scale import (
    object_crops,
    relative_box_side,
    scene_size_range,
    scene_zoom_range,
    work_area_colour,
)


def _rows(cls: str, side: float, n: int, split: str = "train", image_side: int = 200) -> list[dict]:
    return [{"image": f"{cls}_{split}_{i}.png", "class_name": cls, "role": "known", "split": split,
             "x1": 10.0, "y1": 10.0, "x2": 10.0 + side, "y2": 10.0 + side,
             "width": image_side * 2, "height": image_side} for i in range(n)]


def test_close_up_views_are_zoomed_out_to_the_scenes_object_size():
    manifest = pd.DataFrame(_rows("old", 40, 10) + _rows("new", 100, 10) + _rows("old", 200, 5, "test"))
    assert relative_box_side(manifest.iloc[:1]).item() == pytest.approx(0.2)
    lo, hi = scene_zoom_range(manifest, ["new"], ["old"], jitter=0.2)
    assert (lo, hi) == pytest.approx((2.0, 3.0))  # 2.5x the old size, +-20 %; test rows ignored
    assert scene_size_range(manifest, ["old"]) == pytest.approx((0.2, 0.2))


def test_views_at_scene_scale_or_without_old_classes_are_left_alone():
    same = pd.DataFrame(_rows("old", 40, 10) + _rows("new", 44, 10))
    assert scene_zoom_range(same, ["new"], ["old"]) is None
    alone = pd.DataFrame(_rows("new", 100, 10))
    assert scene_zoom_range(alone, ["new"], ["old"]) is None
    assert scene_size_range(alone, ["old"]) is None


def test_object_crops_keep_a_margin_and_the_box_inside(tmp_path):
    image = np.full((100, 200, 3), (250, 240, 230), np.uint8)  # BGR: a bluish-white work area
    cv2.rectangle(image, (50, 20), (89, 59), (0, 0, 255), -1)  # a red object, 40 px
    cv2.imwrite(str(tmp_path / "view.png"), image)
    manifest = pd.DataFrame([{"image": "view.png", "class_name": "kiwi", "role": "known",
                              "split": "train", "x1": 50.0, "y1": 20.0, "x2": 90.0, "y2": 60.0,
                              "width": 200, "height": 100}])
    [(crop, box, label)] = object_crops(manifest, ["kiwi"], ["apple", "kiwi"], tmp_path, margin=0.25)
    assert label == 2 and crop.shape == (3, 60, 60)
    assert box.tolist() == [10.0, 10.0, 50.0, 50.0]
    assert crop[0, 30, 30] > 0.95 and crop[2, 30, 30] < 0.05  # RGB: red inside the box
    assert work_area_colour([tmp_path / "view.png"]) == pytest.approx((230 / 255, 240 / 255, 250 / 255))
    with pytest.raises(FileNotFoundError):
        work_area_colour([tmp_path / "missing.png"])
