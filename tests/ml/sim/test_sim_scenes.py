"""Base scenes and unknown-object images: counts, boxes, determinism, shadows."""

from __future__ import annotations

import math
from dataclasses import replace

import cv2
import numpy as np
import pandas as pd
import pytest
from conftest import plain, tiny, tree_digest

from ml.sim import (
    COLUMNS,
    View,
    render_base_scenes,
    render_object,
    render_unknown_images,
    sample_instance,
)
from ml.sim.compose import box_iou, warp_sprite
from ml.sim.lighting import paper_texture, sample_lighting
from ml.sim.rng import make_rng
from ml.sim.scene import photograph

CLASSES = ["apple", "banana", "lemon"]


def test_counts_per_class_and_boxes_inside(tmp_path, sim):
    df = render_base_scenes(tmp_path, CLASSES, 6, sim, seed=1, image_format="png")
    assert list(df.columns) == list(COLUMNS)
    assert df.class_name.value_counts().to_dict() == {c: 6 for c in CLASSES}
    assert ((df.x1 >= 0) & (df.y1 >= 0) & (df.x2 <= 160) & (df.y2 <= 120)).all()
    assert ((df.x2 > df.x1) & (df.y2 > df.y1)).all()
    assert (df.width == 160).all() and (df.height == 120).all()
    per_image = df.groupby("file").size()
    assert per_image.max() <= sim.objects_per_scene_max
    for file in df.file.unique():
        image = cv2.imread(str(tmp_path / file))
        assert image.shape == (120, 160, 3)
    written = pd.read_csv(tmp_path / "ground_truth.csv")
    pd.testing.assert_frame_equal(written, df)


def test_boxes_of_one_image_overlap_little(tmp_path):
    sim = tiny(objects_per_scene_min=3, objects_per_scene_max=4)
    df = render_base_scenes(tmp_path, CLASSES, 8, sim, seed=2)
    for _, group in df.groupby("file"):
        boxes = group[["x1", "y1", "x2", "y2"]].to_numpy()
        for i in range(len(boxes)):
            for j in range(i + 1, len(boxes)):
                assert box_iou(boxes[i], boxes[j]) < sim.max_box_iou + 0.05


def test_same_seed_same_bytes_other_seed_other_bytes(tmp_path, sim):
    for name, seed in (("a", 5), ("b", 5), ("c", 6)):
        render_base_scenes(tmp_path / name, ["tomato", "lime"], 3, sim, seed=seed)
        render_unknown_images(tmp_path / name, ["mug", "bolt"], 1, sim, seed=seed)
    a, b, c = (tree_digest(tmp_path / n) for n in "abc")
    assert a == b
    common = a.keys() & c.keys()
    assert len(common) >= 4 and all(a[k] != c[k] for k in common)


def test_true_boxes_match_the_rendered_object(tmp_path):
    sim = plain()
    kinds = ["tomato", "kiwi", "plum", "key", "banana"]
    df = render_unknown_images(tmp_path, kinds, 2, sim, seed=3, image_format="png")
    assert len(df) == 10
    for row in df.itertuples():
        image = cv2.imread(str(tmp_path / row.file)).astype(int)
        paper = np.median(image.reshape(-1, 3), axis=0)
        ys, xs = np.nonzero(np.abs(image - paper).max(axis=2) > 12)
        found = (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)
        truth = (row.x1, row.y1, row.x2, row.y2)
        assert np.abs(np.subtract(found, truth)).max() <= 2, (row.file, found, truth)


def test_box_is_the_visible_alpha():
    sim = plain()
    rng = make_rng(0)
    light = sample_lighting(rng, sim)
    paper = paper_texture(rng, 120, 160, 0.0)
    a = warp_sprite(
        render_object(sample_instance("orange", rng), View(), 50, light.direction(), 0.4),
        (60, 60),
        0,
        (0, 0),
    )
    b = warp_sprite(
        render_object(sample_instance("lemon", rng), View(), 50, light.direction(), 0.4),
        (95, 60),
        0,
        (0, 0),
    )
    _, (box_a, box_b) = photograph([a, b], light, paper, rng, sim)
    assert box_b == b.box()  # on top: its whole alpha
    full = a.box()
    assert box_a[0] == full[0] and box_a[2] < full[2]  # b hides a's right side
    _, (alone,) = photograph([a], light, paper, rng, sim)
    assert alone == full


def _shadow_scene(strength):
    sim = plain(shadow_strength=strength)
    rng = make_rng(4)
    light = replace(sample_lighting(rng, sim), azimuth=0.0, elevation=math.radians(40))
    paper = paper_texture(rng, 120, 160, 0.0)
    sprite = render_object(
        sample_instance("apple", rng), View(), 40, light.direction(), light.ambient
    )
    placed = warp_sprite(sprite, (80, 60), 0, (0, 0))
    image, (box,) = photograph([placed], light, paper, rng, sim)
    return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY).astype(float), box


@pytest.mark.parametrize("strength", [0.45, 0.0])
def test_shadow_falls_away_from_the_lamp(strength):
    grey, (x1, y1, x2, y2) = _shadow_scene(strength)  # lamp to the right: shadow to the left
    cy = (y1 + y2) // 2
    shadow_side = grey[cy - 3 : cy + 4, x1 - 8 : x1 - 2].mean()
    lit_side = grey[cy - 3 : cy + 4, x2 + 2 : x2 + 8].mean()
    far = grey[:10, :10].mean()
    if strength > 0:
        assert shadow_side < 0.85 * far and shadow_side < 0.85 * lit_side
    else:
        assert abs(shadow_side - far) < 3 and abs(lit_side - far) < 3


def test_unknown_images_counts_and_names(tmp_path, sim):
    progress = []
    df = render_unknown_images(
        tmp_path,
        ["gear", "pen", "sponge"],
        2,
        sim,
        seed=0,
        progress=lambda d, t: progress.append((d, t)),
    )
    assert df.class_name.value_counts().to_dict() == {"gear": 2, "pen": 2, "sponge": 2}
    assert df.file.nunique() == 6
    assert progress[-1] == (6, 6)
    assert (tmp_path / "unknown_ground_truth.csv").is_file()


def test_unknown_class_is_rejected(tmp_path, sim):
    with pytest.raises(ValueError, match="unicorn"):
        render_base_scenes(tmp_path, ["apple", "unicorn"], 1, sim, seed=0)


def test_progress_reaches_the_end(tmp_path, sim):
    calls = []
    render_base_scenes(
        tmp_path, ["plum"], 4, sim, seed=0, progress=lambda d, t: calls.append((d, t))
    )
    assert calls and calls[-1][0] == calls[-1][1]
    assert [d for d, _ in calls] == list(range(1, len(calls) + 1))
