"""The body-map store: hits across instances, exact mirrors, bad entries rebuilt, a bound."""

from __future__ import annotations

import logging

import pytest
import torch

from ml.detector.feature_cache import FeatureSource, FeatureStore
from ml.detector.features import compute_body_features
from ml.detector.model import build_detector
from tests.ml.detector.detector_params import tiny_params

SHA = "ab" + "0" * 62


@pytest.fixture
def model():
    return build_detector(["a", "b"], tiny_params()).eval()


@pytest.fixture
def image() -> torch.Tensor:
    return torch.rand(3, 72, 96, generator=torch.Generator().manual_seed(5))


def _entry_files(root):
    return sorted(root.rglob("*.pt"))


def _equal(a, b) -> bool:
    return a.image_size == b.image_size and all(
        torch.equal(x, y) for x, y in zip(a.maps, b.maps, strict=True))


def test_a_miss_is_computed_stored_and_found_by_the_next_store(model, image, tmp_path):
    first = FeatureStore(model, tmp_path)
    entry = first.get(SHA, image)
    assert first.stats["computed"] == 1 and len(_entry_files(tmp_path)) == 1
    with torch.no_grad():
        (expected,) = compute_body_features(model, [image])
    assert _equal(entry, expected)
    again = FeatureStore(model, tmp_path)
    assert _equal(again.get(SHA, torch.zeros(1)), expected)  # the image is not even read
    assert again.stats == {"hits": 1}


def test_the_mirrored_entry_is_the_mirrored_image_s_maps(model, image, tmp_path):
    store = FeatureStore(model, tmp_path)
    with torch.no_grad():
        (expected,) = compute_body_features(model, [image.flip(-1)])
    assert _equal(store.get(SHA, image, mirrored=True), expected)
    assert not _equal(store.get(SHA, image, mirrored=False), expected)
    assert len(_entry_files(tmp_path)) == 2


def test_computing_leaves_the_model_s_modes_and_batchnorm_statistics(tmp_path, image):
    scratch = build_detector(["a"], tiny_params(backbone="mobilenet_v3_large_fpn")).train()
    stats = {k: v.clone() for k, v in scratch.backbone.body.state_dict().items()}
    FeatureStore(scratch, tmp_path).get(SHA, image)
    assert scratch.training and scratch.backbone.body.training
    assert all(torch.equal(stats[k], v) for k, v in scratch.backbone.body.state_dict().items())


def _corrupt_truncated(path):
    path.write_bytes(path.read_bytes()[:100])


def _corrupt_shape(path):
    saved = torch.load(path, weights_only=True)
    saved["maps"][0] = saved["maps"][0][:, :-1]
    torch.save(saved, path)


def _corrupt_body(path):
    saved = torch.load(path, weights_only=True)
    saved["fingerprint"] = "0" * 64  # another champion's body
    torch.save(saved, path)


def _corrupt_values(path):
    saved = torch.load(path, weights_only=True)
    saved["maps"][1][0, 0, 0] = float("nan")
    torch.save(saved, path)


@pytest.mark.parametrize("corrupt", [_corrupt_truncated, _corrupt_shape, _corrupt_body, _corrupt_values])
def test_a_bad_entry_is_detected_rebuilt_and_never_used(model, image, tmp_path, corrupt, caplog):
    expected = FeatureStore(model, tmp_path).get(SHA, image)
    (path,) = _entry_files(tmp_path)
    corrupt(path)
    store = FeatureStore(model, tmp_path)
    with caplog.at_level(logging.WARNING):
        got = store.get(SHA, image)
    assert _equal(got, expected)
    assert store.stats["rebuilt"] == 1 and store.stats["computed"] == 1
    assert "unusable" in caplog.text
    assert FeatureStore(model, tmp_path).get(SHA, torch.zeros(1)) is not None  # whole again


def test_another_body_has_its_own_entries(model, image, tmp_path):
    FeatureStore(model, tmp_path).get(SHA, image)
    other = build_detector(["a", "b"], tiny_params(min_size=80)).eval()
    store = FeatureStore(other, tmp_path)
    store.get(SHA, image)
    assert store.stats["computed"] == 1 and len(_entry_files(tmp_path)) == 2


def test_trim_removes_the_least_recently_used_first(model, tmp_path):
    store = FeatureStore(model, tmp_path)
    shas = [f"{i:02d}" + "0" * 62 for i in range(4)]
    for i, sha in enumerate(shas):
        store.get(sha, torch.rand(3, 64, 64))
        for path in _entry_files(tmp_path):  # deterministic ages: the first is the oldest
            if path.name.startswith(sha):
                import os
                os.utime(path, (1000 + i, 1000 + i))
    one = _entry_files(tmp_path)[0].stat().st_size
    store.max_bytes = int(2.5 * one)
    assert store.trim() == 2
    assert sorted(p.name[:2] for p in _entry_files(tmp_path)) == ["02", "03"]


def test_without_a_folder_the_store_is_memory_only(model, image, tmp_path):
    store = FeatureStore(model, None)
    assert store.get(SHA, image) is store.get(SHA, image)
    assert store.stats == {"computed": 1, "hits": 1} and store.trim() == 0


def test_an_unwritable_folder_warns_once_and_goes_on(model, image, tmp_path, caplog):
    blocked = tmp_path / "file"
    blocked.write_text("not a folder")
    store = FeatureStore(model, blocked)
    with caplog.at_level(logging.WARNING):
        store.get(SHA, image)
        store.get("cd" + SHA[2:], image)
    assert caplog.text.count("not written") == 1
    assert store.stats["computed"] == 2


def test_a_source_covers_only_its_images(model):
    source = FeatureSource(FeatureStore(model, None), {"a.jpg": SHA})
    assert source.covers("a.jpg") and not source.covers("b.jpg")
