"""Herding on RoI features, the replay memory file, growing the champion."""

from __future__ import annotations

import numpy as np
import pytest

from ml.detector import build_detector
from ml.engine.data import image_records
from ml.learn import ReplayMemory, box_features, by_class, herding
from ml.learn.candidate import grow_to
from tests.ml.engine.engine_shapes import CLASSES, make_shapes, tiny_model_params


@pytest.fixture(scope="module")
def shapes(tmp_path_factory):
    root = tmp_path_factory.mktemp("shapes")
    manifest = make_shapes(root, per_class=5, pairs=2)
    return root, manifest, image_records(manifest, CLASSES)


def test_herding_follows_the_mean_better_than_its_worst_pick():
    rng = np.random.default_rng(0)
    features = np.concatenate([rng.normal(0, 1, (40, 8)), rng.normal(6, 1, (2, 8))])  # 2 outliers
    picked = herding(features, 5)
    assert len(set(picked)) == 5 and not {40, 41} & set(picked)
    unit = features / np.linalg.norm(features, axis=1, keepdims=True)
    gap = np.linalg.norm(unit[picked].mean(0) - unit.mean(0))
    worst = np.linalg.norm(unit[[40, 41, 0, 1, 2]].mean(0) - unit.mean(0))
    assert gap < worst
    assert len(herding(features, 100)) == 42 and herding(features[:0], 3) == []


def test_box_features_one_row_per_record(shapes):
    root, _, records = shapes
    model = build_detector(CLASSES, tiny_model_params())
    features = box_features(model, records[:6], root, batch_size=4)
    assert features.shape == (6, 16) and np.isfinite(features).all()
    # the pair images' rows average only their own class's box
    again = box_features(model, records[:6], root, batch_size=1)
    np.testing.assert_allclose(features, again, rtol=1e-4, atol=1e-5)


def test_herding_reads_cached_body_maps_and_picks_as_from_the_pixels(shapes):
    from ml.detector.feature_cache import FeatureStore

    root, _, records = shapes
    model = build_detector(CLASSES, tiny_model_params())
    store = FeatureStore(model, None)
    maps = lambda record: store.get(record.image, root / record.image)  # noqa: E731
    from_maps = box_features(model, records[:6], root, maps=maps)
    assert store.stats["computed"] == 6 and model.training  # the model's mode is given back
    np.testing.assert_allclose(from_maps, box_features(model, records[:6], root), rtol=1e-4, atol=1e-5)
    groups = by_class(records, CLASSES)
    picks = [ReplayMemory().choose(CLASSES[0], groups[CLASSES[0]], 3, "herding", model=model,
                                   data_root=root, maps=m) for m in (maps, None)]
    assert picks[0] == picks[1]


def test_replay_memory_chooses_saves_and_notices_stale(shapes, tmp_path):
    root, _, records = shapes
    groups = by_class(records, CLASSES)
    memory = ReplayMemory()
    assert memory.missing(groups, 3, "herding") == CLASSES
    model = build_detector(CLASSES, tiny_model_params())
    for name in CLASSES:
        chosen = memory.choose(name, groups[name], 3, "herding", model=model, data_root=root,
                               model_version="1")
        assert len(chosen) == 3 and set(chosen) <= {r.image for r in groups[name]}
    memory.save(tmp_path / "memory.json")
    loaded = ReplayMemory.load(tmp_path / "memory.json")
    assert loaded.missing(groups, 3, "herding") == []
    assert loaded.missing(groups, 3, "random") == CLASSES  # chosen another way
    fewer = {CLASSES[0]: groups[CLASSES[0]][:1], CLASSES[1]: groups[CLASSES[1]]}
    assert loaded.missing(fewer, 3, "herding") == [CLASSES[0]]  # its images left the data
    assert ReplayMemory.load(tmp_path / "absent.json").entries == {}


def test_grow_to_adds_what_the_champion_lacks():
    champion = build_detector(["disc"], tiny_model_params())
    grown, added = grow_to(champion, ["disc", "square", "blob"])
    assert added == ["square", "blob"] and grown.classes == ["disc", "square", "blob"]
    assert champion.classes == ["disc"]
    same, none = grow_to(champion, ["disc"])
    assert none == [] and same is champion
    with pytest.raises(ValueError, match="no longer has active"):
        grow_to(grown, ["disc"])


def test_the_backbone_learns_at_a_fraction_of_the_heads_rate():
    from ml.config import TrainParams
    from ml.engine.runner import build_optimizer

    model = build_detector(["disc"], tiny_model_params())
    optimizer = build_optimizer(model, TrainParams(lr=0.01), {"backbone.": 0.1})
    lrs = sorted(g["lr"] for g in optimizer.param_groups)
    assert lrs == pytest.approx([0.001, 0.01])
    backbone = {id(p) for p in model.backbone.parameters()}
    slow = next(g for g in optimizer.param_groups if g["lr"] == pytest.approx(0.001))
    assert {id(p) for p in slow["params"]} == backbone
