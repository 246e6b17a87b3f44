import cv2
import numpy as np
import pandas as pd
import pytest

from ml.learn.scene_scale import (
    relative_box_side,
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
    assert (lo, hi) == pytest.approx((2.5, 3.0))  # 2.5x the one old size, 20 % beyond; test rows ignored


def test_the_zoom_spans_every_old_classs_size():
    manifest = pd.DataFrame(_rows("small", 20, 5) + _rows("large", 50, 5) + _rows("new", 100, 10))
    assert scene_zoom_range(manifest, ["new"], ["small", "large"], jitter=0.2) == pytest.approx((2.0, 6.0))


def test_views_at_scene_scale_or_without_old_classes_are_left_alone():
    same = pd.DataFrame(_rows("old", 40, 10) + _rows("new", 44, 10))
    assert scene_zoom_range(same, ["new"], ["old"]) is None
    alone = pd.DataFrame(_rows("new", 100, 10))
    assert scene_zoom_range(alone, ["new"], ["old"]) is None


def test_the_work_areas_colour_is_the_median_of_the_views_frames(tmp_path):
    image = np.full((100, 200, 3), (250, 240, 230), np.uint8)  # BGR: a bluish-white work area
    cv2.rectangle(image, (50, 20), (89, 59), (0, 0, 255), -1)  # a red object inside the frame
    cv2.imwrite(str(tmp_path / "view.png"), image)
    assert work_area_colour([tmp_path / "view.png"]) == pytest.approx((230 / 255, 240 / 255, 250 / 255))
    with pytest.raises(FileNotFoundError):
        work_area_colour([tmp_path / "missing.png"])
