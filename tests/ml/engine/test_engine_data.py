from __future__ import annotations

import numpy as np
import pytest
import torch
from engine_shapes import CLASSES, make_shapes, tiny_model_params, tiny_train_params
from torchvision import tv_tensors

from ml.engine import (
    DetectionDataset,
    EpochSampler,
    ManifestError,
    RandomRot90,
    collate,
    holdout_split,
    image_records,
    train_transforms,
)
from ml.engine.presets import scene_zoom_out


def test_known_rows_of_the_classes_become_targets(tmp_path):
    manifest = make_shapes(tmp_path, per_class=2)
    records = image_records(manifest, ["square", "disc"])  # label order follows the class list
    by_group = {g: [r for r in records if r.group == g] for g in ("disc", "square", "background")}
    assert all(list(r.labels) == [2] for r in by_group["disc"]) and len(by_group["disc"]) == 2
    assert all(list(r.labels) == [1] for r in by_group["square"])
    assert len(by_group["background"]) == 2 and all(len(r.boxes) == 0 for r in by_group["background"])
    box = manifest[manifest["class_name"] == "square"].iloc[0][["x1", "y1", "x2", "y2"]].tolist()
    assert by_group["square"][0].boxes[0].tolist() == box


def test_other_known_classes_are_dropped_or_unknown(tmp_path):
    manifest = make_shapes(tmp_path, per_class=2, backgrounds=1, unknowns=1)
    dropped = image_records(manifest, ["square"])
    assert not any("disc" in r.image for r in dropped)
    assert {r.group for r in dropped} == {"square", "background", "unknown"}
    unknown = next(r for r in dropped if r.group == "unknown")
    assert len(unknown.boxes) == 0 and len(unknown.unknown_boxes) == 1
    kept = image_records(manifest, ["square"], other_known="unknown")
    disc = [r for r in kept if "disc" in r.image]
    assert len(disc) == 2 and all(len(r.boxes) == 0 and len(r.unknown_boxes) == 1 for r in disc)


def test_unusable_boxes_and_columns(tmp_path):
    manifest = make_shapes(tmp_path, per_class=1)
    manifest.loc[0, "x2"] = manifest.loc[0, "x1"]  # degenerate
    records = image_records(manifest, CLASSES)
    assert len(records[0].boxes) == 0 and len(records[1].boxes) == 1
    with pytest.raises(ManifestError, match="split"):
        image_records(manifest.drop(columns=["split"]), CLASSES)


def test_holdout_keeps_every_class_watched():
    from ml.engine.data import ImageRecord

    recs = [ImageRecord(f"{g}{i}", np.zeros((0, 4), np.float32), np.zeros(0, np.int64), group=g)
            for g, n in (("old", 20), ("new", 3), ("background", 1)) for i in range(n)]
    train, held = holdout_split(recs, 0.1, seed=0)
    assert sorted(r.group for r in held) == ["new", "old", "old"]
    assert len(train) + len(held) == len(recs)
    assert holdout_split(recs, 0.1, seed=0)[1] == held  # seeded


def test_dataset_reads_rgb_and_boxes(tmp_path):
    manifest = make_shapes(tmp_path, per_class=1)
    ds = DetectionDataset(image_records(manifest, CLASSES), tmp_path)
    image, target = ds[0]  # a red disc
    assert image.dtype == torch.float32 and image.shape == (3, 96, 128) and image.max() <= 1.0
    x1, y1, x2, y2 = target["boxes"][0].round().int().tolist()
    centre = image[:, (y1 + y2) // 2, (x1 + x2) // 2]
    assert centre[0] > 0.8 and centre[2] < 0.3  # R high, B low: RGB, not BGR
    assert target["labels"].tolist() == [1]
    images, targets = collate([ds[0], ds[1]])
    assert len(images) == 2 and targets[1]["labels"].tolist() == [2]


@pytest.mark.parametrize("k", [0, 1, 2, 3])
def test_rot90_moves_boxes_exactly(k):
    image = torch.ones(3, 40, 60)
    image[:, 5:15, 30:50] = 0.0
    boxes = tv_tensors.BoundingBoxes(
        torch.tensor([[30.0, 5.0, 50.0, 15.0]]), format="XYXY", canvas_size=(40, 60)
    )
    t = RandomRot90()
    out_img = t.transform(tv_tensors.Image(image), {"k": k})
    out_box = t.transform(boxes, {"k": k})
    ys, xs = torch.nonzero(out_img[0] < 0.5, as_tuple=True)
    drawn = [xs.min().item(), ys.min().item(), xs.max().item() + 1, ys.max().item() + 1]
    assert out_box[0].tolist() == drawn
    assert tuple(out_box.canvas_size) == tuple(out_img.shape[-2:])


def test_augmentation_is_deterministic_per_epoch_and_index(tmp_path):
    manifest = make_shapes(tmp_path, per_class=2)
    params = tiny_train_params(color_jitter=0.3, scale_min=0.8, scale_max=1.2, rotation_deg=10.0)
    ds = DetectionDataset(image_records(manifest, CLASSES), tmp_path, train_transforms(params), seed=3)
    a, ta = ds[1]
    state = torch.get_rng_state()
    b, tb = ds[1]
    assert torch.equal(state, torch.get_rng_state())  # global RNG untouched
    assert torch.equal(a, b) and torch.equal(ta["boxes"], tb["boxes"])
    views = set()
    for epoch in range(6):
        ds.set_epoch(epoch)
        views.add(tuple(ds[1][1]["boxes"].reshape(-1).round().tolist()))
    assert len(views) > 1


def test_epoch_sampler_is_a_pure_function_of_epoch_and_resumes_mid_epoch():
    s = EpochSampler(10, seed=1)
    s.set_epoch(2)
    full = list(s)
    s.set_epoch(2, start=4)
    assert list(s) == full[4:] and len(s) == 6
    s.set_epoch(3)
    assert list(s) != full and sorted(s) == list(range(10))


def test_group_transforms_run_on_their_group_only(tmp_path):
    manifest = make_shapes(tmp_path, per_class=1)
    records = image_records(manifest, CLASSES)
    zoom = scene_zoom_out((2.0, 2.0), (1.0, 1.0, 1.0), p=1.0)
    plain = DetectionDataset(records, tmp_path)
    zoomed = DetectionDataset(records, tmp_path, group_transforms={"disc": zoom})
    disc = next(i for i, r in enumerate(records) if r.group == "disc")
    square = next(i for i, r in enumerate(records) if r.group == "square")
    assert zoomed[disc][0].shape == (3, 192, 256)  # the canvas doubled, the disc kept its size
    side = zoomed[disc][1]["boxes"][0, 2:] - zoomed[disc][1]["boxes"][0, :2]
    assert torch.allclose(side, plain[disc][1]["boxes"][0, 2:] - plain[disc][1]["boxes"][0, :2])
    assert torch.equal(zoomed[square][0], plain[square][0])


def _source(tmp_path, records, hflip: float):
    from ml.detector.feature_cache import FeatureSource, FeatureStore
    from ml.detector.model import build_detector

    model = build_detector(CLASSES, tiny_model_params()).eval()
    sha_of = {r.image: f"{i:064x}" for i, r in enumerate(records) if r.group != "square"}
    return model, FeatureSource(FeatureStore(model, tmp_path / "features"), sha_of, hflip)


def test_covered_images_come_as_body_maps_with_their_boxes_mirrored_alike(tmp_path):
    from ml.detector.features import BodyFeatures, compute_body_features

    manifest = make_shapes(tmp_path, per_class=3)
    records = image_records(manifest, CLASSES)
    model, source = _source(tmp_path, records, hflip=0.5)
    ds = DetectionDataset(records, tmp_path, train_transforms(tiny_train_params()), seed=1,
                          features=source)
    plain = DetectionDataset(records, tmp_path)
    disc = [i for i, r in enumerate(records) if r.group == "disc"]
    flips = set()
    for epoch in range(6):
        ds.set_epoch(epoch)
        for i in disc:
            item, target = ds[i]
            assert isinstance(item, BodyFeatures)
            image, truth = plain[i]
            mirrored = not torch.equal(target["boxes"], truth["boxes"])
            flips.add(mirrored)
            with torch.no_grad():
                (want,) = compute_body_features(model, [image.flip(-1) if mirrored else image])
            assert all(torch.equal(a, b) for a, b in zip(item.maps, want.maps, strict=True))
            if mirrored:
                x1, y1, x2, y2 = truth["boxes"][0].tolist()
                assert target["boxes"][0].tolist() == [128 - x2, y1, 128 - x1, y2]
    assert flips == {True, False}  # both orientations drawn, each under the sample's seed
    square = next(i for i, r in enumerate(records) if r.group == "square")
    assert isinstance(ds[square][0], torch.Tensor)  # not covered: pixels, augmented


def test_group_transforms_keep_their_group_on_pixels(tmp_path):
    manifest = make_shapes(tmp_path, per_class=1)
    records = image_records(manifest, CLASSES)
    _, source = _source(tmp_path, records, hflip=0.0)
    zoom = scene_zoom_out((2.0, 2.0), (1.0, 1.0, 1.0), p=1.0)
    ds = DetectionDataset(records, tmp_path, group_transforms={"disc": zoom}, features=source)
    disc = next(i for i, r in enumerate(records) if r.group == "disc")
    assert ds[disc][0].shape == (3, 192, 256)
