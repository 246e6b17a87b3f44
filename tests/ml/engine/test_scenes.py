"""Scenes composed from cut-outs: the masks, the boxes after pasting and hiding, the training."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest
import torch
from engine_shapes import CLASSES, make_shapes, tiny_model_params, tiny_train_params

from ml.config import EvaluateParams
from ml.detector import build_detector
from ml.engine import train_detector
from ml.engine.data import DetectionDataset, image_records
from ml.engine.runner import scene_transforms, training_scenes, with_scenes
from ml.engine.scenes import ComposeScene, Cutout, CutoutBank, compose, grabcut_mask, scene_canvas
from ml.image_io import read_image
from ml.learn.candidate import new_object_scenes
from ml.openset.rejection import fit_unknown_rejection
from tests.conftest import shared_data

RED, BLUE, GREEN = (1.0, 0.0, 0.0), (0.0, 0.0, 1.0), (0.0, 1.0, 0.0)


def _solid(colour, height: int, width: int, label: int) -> Cutout:
    pixels = torch.tensor(colour).view(3, 1, 1).expand(3, height, width).clone()
    return Cutout(pixels, torch.ones(height, width), label)


def _box_of(image: torch.Tensor, colour) -> list[float]:
    """The tight XYXY box (x2/y2 exclusive) of the pixels of exactly ``colour``."""
    match = (image - torch.tensor(colour).view(3, 1, 1)).abs().sum(0) < 1e-4
    ys, xs = torch.nonzero(match, as_tuple=True)
    return [float(xs.min()), float(ys.min()), float(xs.max()) + 1, float(ys.max()) + 1]


def test_grabcut_in_the_box_finds_the_real_objects_mask():
    eth80 = shared_data("eth80")
    rows = pd.read_csv(eth80 / "boxes.csv").groupby("category").nth(17)  # one view a class
    for row in rows.itertuples():
        image = read_image(eth80 / row.image)
        truth = cv2.imread(str(eth80 / row.mask), cv2.IMREAD_GRAYSCALE) > 127
        mask = grabcut_mask(image, (row.xmin, row.ymin, row.xmax, row.ymax))
        assert mask is not None and mask.shape == truth.shape
        iou = (mask & truth).sum() / (mask | truth).sum()
        assert iou > 0.85, (row.image, iou)


def test_grabcut_gives_no_cut_out_where_nothing_stands_out():
    flat = torch.full((3, 64, 64), 0.8)
    assert grabcut_mask(flat, (10, 10, 50, 50)) is None


def test_each_box_is_what_is_left_visible_of_its_object():
    background = torch.tensor(GREEN).view(3, 1, 1).expand(3, 40, 40).clone()
    hidden_half = [_solid(RED, 40, 40, 1), _solid(BLUE, 40, 20, 2)]  # blue covers half of red
    for seed in range(5):
        generator = torch.Generator().manual_seed(seed)
        image, boxes, labels = compose(background, hidden_half, size_range=(1.0, 1.0),
                                       min_visible=0.4, blur_max=0.0, hflip=0.0, generator=generator)
        assert labels.tolist() == [1, 2]
        assert boxes[0].tolist() == _box_of(image, RED)  # red's box shrank to its visible part
        assert boxes[1].tolist() == _box_of(image, BLUE)


def test_an_object_hidden_beyond_min_visible_loses_its_box():
    background = torch.zeros(3, 40, 40)
    image, boxes, labels = compose(background, [_solid(RED, 40, 40, 1), _solid(BLUE, 40, 40, 2)],
                                   size_range=(1.0, 1.0), blur_max=0.0, hflip=0.0)
    assert labels.tolist() == [2] and boxes.tolist() == [[0.0, 0.0, 40.0, 40.0]]
    mostly_hidden = [_solid(RED, 40, 40, 1), _solid(BLUE, 40, 30, 2)]  # red keeps 25 %
    _, _, labels = compose(background, mostly_hidden, size_range=(1.0, 1.0), min_visible=0.4,
                           blur_max=0.0, hflip=0.0)
    assert labels.tolist() == [2]


def test_objects_are_pasted_at_the_asked_size_and_inside_the_picture():
    background = torch.zeros(3, 300, 400)
    generator = torch.Generator().manual_seed(3)
    for tall in (True, False):  # the longer side is sized, whichever it is
        cut = _solid(RED, 50, 25, 1) if tall else _solid(RED, 25, 50, 1)
        image, boxes, _ = compose(background, [cut], size_range=(0.2, 0.4), blur_max=0.0,
                                  generator=generator)
        longer = float(max(boxes[0, 3] - boxes[0, 1], boxes[0, 2] - boxes[0, 0]))
        assert 0.2 * 300 - 1 <= longer <= 0.4 * 300 + 1
        assert boxes[0, 0] >= 0 and boxes[0, 2] <= 400 and boxes[0, 3] <= 300


def test_a_scene_canvas_is_the_camera_shape_from_a_square_photo_or_a_wide_one():
    assert tuple(scene_canvas(torch.rand(3, 348, 348), 384).shape) == (3, 384, 384)
    assert tuple(scene_canvas(torch.rand(3, 300, 900), 384).shape) == (3, 384, 512)


def _shapes_with_backgrounds(tmp_path, backgrounds: int):
    root = tmp_path / "data"
    manifest = make_shapes(root, per_class=6, backgrounds=0, size=(128, 96))
    # grey noise: busy, but no colour, so an object's pixels tell themselves apart from it
    clutter = np.repeat(np.random.default_rng(0).integers(0, 255, (96, 128, 1), dtype=np.uint8), 3, axis=2)
    rows = []
    for i in range(backgrounds):
        name = f"images/clutter_{i}.png"
        cv2.imwrite(str(root / name), clutter)
        rows.append({**manifest.iloc[0].to_dict(), "image": name, "class_name": "", "class_id": -1,
                     "role": "background", "x1": np.nan, "y1": np.nan, "x2": np.nan, "y2": np.nan})
    return root, pd.concat([manifest, pd.DataFrame(rows)], ignore_index=True)


def test_scene_samples_carry_boxes_of_the_pasted_objects_on_a_background(tmp_path):
    root, manifest = _shapes_with_backgrounds(tmp_path, backgrounds=2)
    records = image_records(manifest, CLASSES)
    params = tiny_train_params(scene_p=1.0, scene_max_objects=3, scene_short_side=96)
    transforms = scene_transforms(records, root, params)
    assert set(transforms) == set(CLASSES)  # every known group; backgrounds stay as they are
    dataset = DetectionDataset(records, root, group_transforms=transforms, seed=1)
    known = [i for i, r in enumerate(records) if r.group != "background"]
    for index in known[:8]:
        image, target = dataset[index]
        assert tuple(image.shape) == (3, 96, 128)
        assert 1 <= len(target["labels"]) <= 3
        assert set(target["labels"].tolist()) <= {1, 2}
        for box in target["boxes"]:  # each box holds a coloured object, not the grey clutter
            x1, y1, x2, y2 = box.int().tolist()
            patch = image[:, y1:y2, x1:x2]
            saturated = (patch.max(0).values - patch.min(0).values) > 0.5
            assert saturated.float().mean() > 0.3
    again, _ = dataset[known[0]]
    assert torch.equal(again, dataset[known[0]][0])  # seeded per sample


def test_with_scenes_the_background_pictures_are_canvases_not_pictures(tmp_path):
    root, manifest = _shapes_with_backgrounds(tmp_path, backgrounds=2)
    records = image_records(manifest, CLASSES)
    kept, transforms = with_scenes(records, root, tiny_train_params(scene_p=0.5), None)
    assert len(records) - len(kept) == 2 and all(r.group != "background" for r in kept)
    assert set(transforms) == set(CLASSES)
    off, none = with_scenes(records, root, tiny_train_params(scene_p=0.0), None)
    assert len(off) == len(records) and none == {}


def test_no_background_pictures_no_scenes(tmp_path, caplog):
    root, manifest = _shapes_with_backgrounds(tmp_path, backgrounds=0)
    assert scene_transforms(image_records(manifest, CLASSES), root, tiny_train_params(scene_p=0.5)) == {}
    assert "no background pictures" in caplog.text


def test_training_scenes_are_the_train_splits_and_none_when_scenes_are_off(tmp_path):
    root, manifest = _shapes_with_backgrounds(tmp_path, backgrounds=2)
    params = tiny_train_params(scene_p=0.5)
    assert set(training_scenes(manifest, CLASSES, root, params)) == set(CLASSES)
    assert training_scenes(manifest, CLASSES, root, tiny_train_params(scene_p=0.0)) == {}
    held_out = manifest.assign(split=np.where(manifest["role"] == "background", "test", manifest["split"]))
    assert training_scenes(held_out, CLASSES, root, params) == {}  # no background in train


def test_a_registration_composes_only_its_new_views_into_scenes(tmp_path):
    root, manifest = _shapes_with_backgrounds(tmp_path, backgrounds=2)
    new = CLASSES[1]
    scenes = new_object_scenes(manifest, [new], CLASSES, root, tiny_train_params(scene_short_side=96), 1.0)
    assert list(scenes) == [new]  # the replayed pictures keep their cached body maps
    records = [r for r in image_records(manifest, CLASSES) if r.group == new]
    image, target = DetectionDataset(records, root, group_transforms=scenes, seed=0)[0]
    assert tuple(image.shape) == (3, 96, 128) and len(target["labels"]) >= 1
    assert new_object_scenes(manifest, [new], CLASSES, root, tiny_train_params(), 0.0) == {}
    no_backgrounds = manifest[manifest["role"] != "background"]
    assert new_object_scenes(no_backgrounds, [new], CLASSES, root, tiny_train_params(), 1.0) == {}


class _CountingScenes:
    """The scene transform, counting the pictures it was asked to compose."""

    def __init__(self, scene: ComposeScene) -> None:
        self.scene, self.calls = scene, 0

    def __call__(self, image, target):
        self.calls += 1
        return self.scene(image, target)


def test_the_unknown_rule_is_fitted_on_the_scenes_training_composed(tmp_path):
    root, manifest = _shapes_with_backgrounds(tmp_path, backgrounds=2)
    scenes = training_scenes(manifest, CLASSES, root, tiny_train_params(scene_p=1.0, scene_short_side=64))
    counting = {group: _CountingScenes(scene) for group, scene in scenes.items()}
    torch.manual_seed(0)
    model = build_detector(CLASSES, tiny_model_params(min_size=64, max_size=96))
    fit_unknown_rejection(model.eval(), manifest, root, EvaluateParams(), max_images=6,
                          group_transforms=counting)
    assert sum(c.calls for c in counting.values()) == 6  # every picture the fit saw


def test_compose_scene_needs_backgrounds():
    with pytest.raises(ValueError, match="background"):
        ComposeScene(CutoutBank([], 4), [], 0.5, 3, (0.2, 0.4), 96, 0.4)


@pytest.mark.slow
def test_a_tiny_detector_trains_on_scenes(tmp_path):
    root, manifest = _shapes_with_backgrounds(tmp_path, backgrounds=3)
    torch.manual_seed(0)
    model = build_detector(CLASSES, tiny_model_params(
        backbone="resnet18_fpn", trainable_backbone_layers=0, head_channels=32, min_size=64,
        max_size=96, box_batch_size_per_image=8, rpn_batch_size_per_image=32))
    params = tiny_train_params(max_steps=3, time_budget_s=600.0, scene_p=1.0, scene_short_side=64)
    result = train_detector(model, manifest, root, params, out_dir=tmp_path / "out")
    assert result.steps == 3 and all(np.isfinite(v) for v in result.final_losses.values())
