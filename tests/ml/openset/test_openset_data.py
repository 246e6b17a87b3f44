"""The experiment's datasets: roles and splits (unknown objects train as background)."""

from __future__ import annotations

from pathlib import Path

import pytest

from ml.config import SimParams
from ml.engine.data import image_records
from ml.openset.data import REAL_UNKNOWN_SET, add_real_unknowns, build_eth80_open_set, build_sim_open_set
from tests.conftest import shared_data


def test_sim_open_set_roles_and_splits(tmp_path):
    sim = SimParams(image_width=96, image_height=72)
    manifest, root = build_sim_open_set(tmp_path, sim, 0, train_instances=2, test_instances=1,
                                        background_kinds=["mug", "bolt"], background_images=2,
                                        unseen={"kiwi": 1, "ficus": 1})
    train, test = manifest[manifest["split"] == "train"], manifest[manifest["split"] == "test"]
    assert set(train[train["role"] == "unknown"]["class_name"]) == {"mug", "bolt"}
    assert set(test[test["role"] == "unknown"]["class_name"]) == {"kiwi", "ficus"}
    assert set(manifest[manifest["role"] == "known"]["class_name"]) == {"apple", "tomato", "lime"}
    assert all((root / p).is_file() for p in manifest["image"])
    # the engine trains the unknown-object photos as background: no target boxes
    records = image_records(train, ["apple", "tomato", "lime"])
    background = [r for r in records if r.group == "unknown"]
    assert len(background) == 4 and all(len(r.boxes) == 0 for r in background)
    again, _ = build_sim_open_set(tmp_path, sim, 0)  # reuses the finished render
    assert again.equals(manifest.astype(again.dtypes.to_dict()))


def test_sim_open_set_refuses_overlapping_kinds(tmp_path):
    with pytest.raises(ValueError, match="disjoint"):
        build_sim_open_set(tmp_path, SimParams(), 0, background_kinds=["apple"])


def test_eth80_open_set_splits_by_instance():
    root = shared_data("eth80")
    manifest, data_root = build_eth80_open_set(root, 0)
    assert data_root == root
    known_test = manifest[(manifest["split"] == "test") & (manifest["role"] == "known")]
    known_train = manifest[(manifest["split"] == "train") & (manifest["role"] == "known")]
    assert not set(known_test["image"]) & set(known_train["image"])
    assert all(p.split("/")[1].endswith("5") for p in known_test["image"])  # held-out instance
    assert set(manifest[manifest["role"] == "unknown"]["class_name"]) == {"cow", "pear"}
    assert (manifest[manifest["class_name"] == "cow"]["split"] == "train").all()
    assert (manifest[manifest["class_name"] == "pear"]["split"] == "test").all()
    with pytest.raises(ValueError, match="missing"):
        build_eth80_open_set(root, 0, unseen="zebra")


def test_real_photo_unknowns_join_the_test_without_known_kinds():
    manifest, _ = build_eth80_open_set(shared_data("eth80"), 0)
    fruit = shared_data("fruit-detection")
    joined = add_real_unknowns(manifest, fruit, ["apple", "cup", "car"])
    real = joined[joined["unknown_set"] == REAL_UNKNOWN_SET]
    assert len(joined) == len(manifest) + len(real) and len(real) > 0
    assert set(real["class_name"]) == {"banana", "orange"}  # photos showing an apple are left out
    assert (real["role"] == "unknown").all() and (real["split"] == "test").all()
    assert all(Path(p).is_absolute() and Path(p).is_file() for p in real["image"])
    assert set(joined.loc[joined["class_name"] == "pear", "unknown_set"]) == {"pear"}
    assert set(joined.loc[joined["split"] == "train", "unknown_set"]) == {""}
    with pytest.raises(ValueError, match="no test photo"):
        add_real_unknowns(manifest, fruit, ["apple", "banana", "orange"])


def test_real_photos_can_join_the_training_as_background():
    manifest, _ = build_eth80_open_set(shared_data("eth80"), 0)
    joined = add_real_unknowns(manifest, shared_data("fruit-detection"), ["apple", "cup", "car"],
                               split="train", max_images=20)
    added = joined.iloc[len(manifest):]
    assert added["image"].nunique() == 20 and set(added["class_name"]) == {"banana", "orange"}
    assert (added["split"] == "train").all() and (added["role"] == "unknown").all()
    assert set(added["unknown_set"]) == {""}  # background, not a test set
