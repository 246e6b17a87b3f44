"""DataChange on a plain data folder (no DVC) and the COCO export round trip."""

from __future__ import annotations

import json

import pytest

from ml.dataset.change import DataChange, check_data_dir
from ml.dataset.classes import ClassError, ClassRegistry
from ml.dataset.exporters import export_coco
from ml.dataset.importers import import_coco, import_labelme
from ml.dataset.manifest import ManifestError, read_manifest


def labelme_source(root, image_factory, n=3, label="apple"):
    for i in range(n):
        image_factory(root / f"img{i}.jpg", 64, 48, seed=i)
        doc = {"shapes": [{"label": label if i else "lime", "points": [[5 + i, 4], [40, 30 + i]],
                           "shape_type": "rectangle"}], "imagePath": f"img{i}.jpg"}
        (root / f"img{i}.json").write_text(json.dumps(doc))
    return root


def test_apply_copies_and_assigns_ids(tmp_path, image_factory):
    src = labelme_source(tmp_path / "src", image_factory)
    data = tmp_path / "data"
    result = import_labelme(src, "s1")
    result.change().apply(data)
    manifest = check_data_dir(data)
    classes = ClassRegistry.load(data / "classes.json")
    assert classes.active() == {"lime": 1, "apple": 2}  # in order of first appearance
    assert dict(zip(manifest["class_name"], manifest["class_id"], strict=True)) == {
        "lime": 1, "apple": 2}
    assert sorted(p.name for p in (data / "images" / "s1").iterdir()) == [
        "img0.jpg", "img1.jpg", "img2.jpg"]
    assert (src / "img0.jpg").is_file()  # copied, not moved

    again = import_labelme(src, "s1").change()
    with pytest.raises(ManifestError, match="data/images/s1/img0.jpg already exists"):
        again.apply(data)


def test_apply_checks_hashes_and_classes(tmp_path, image_factory):
    src = labelme_source(tmp_path / "src", image_factory)
    data = tmp_path / "data"
    result = import_labelme(src, "s1")
    image_factory(src / "img1.jpg", 64, 48, seed=99)  # source changed after the scan
    with pytest.raises(ManifestError, match="img1.jpg: the copied file does not match"):
        result.change().apply(data)
    with pytest.raises(ClassError, match="already exists"):
        DataChange(add_classes=["a", "a"]).apply(tmp_path / "other")


def test_remove_and_retire(tmp_path, image_factory):
    data = tmp_path / "data"
    import_labelme(labelme_source(tmp_path / "src", image_factory), "s1").change().apply(data)
    DataChange(remove_images=["images/s1/img0.jpg"], retire_classes=["lime"]).apply(data)
    manifest = check_data_dir(data)
    assert "images/s1/img0.jpg" not in set(manifest["image"])
    assert not (data / "images/s1/img0.jpg").exists()
    assert ClassRegistry.load(data / "classes.json").active() == {"apple": 2}
    with pytest.raises(ManifestError, match="cannot remove images/s1/nope.jpg"):
        DataChange(remove_images=["images/s1/nope.jpg"]).apply(data)


def test_check_data_dir_finds_missing_images(tmp_path, image_factory):
    data = tmp_path / "data"
    import_labelme(labelme_source(tmp_path / "src", image_factory), "s1").change().apply(data)
    (data / "images/s1/img2.jpg").unlink()
    with pytest.raises(ManifestError, match="image images/s1/img2.jpg is not in data/"):
        check_data_dir(data)


def test_coco_export_round_trip(tmp_path, image_factory):
    data = tmp_path / "data"
    import_labelme(labelme_source(tmp_path / "src", image_factory, n=4), "s1").change().apply(data)
    classes = ClassRegistry.load(data / "classes.json")
    manifest = read_manifest(data / "manifest.csv", classes)
    coco = export_coco(manifest, classes, tmp_path / "export.json")
    assert {c["name"]: c["id"] for c in coco["categories"]} == classes.active()
    assert len(coco["images"]) == 4 and len(coco["annotations"]) == 4

    back = import_coco(tmp_path / "export.json", "s1", images_dir=data).rows
    cols = ["image", "sha256", "width", "height", "class_name", "x1", "y1", "x2", "y2"]
    # the export names images relative to data/, the re-import nests them under its session
    back["image"] = back["image"].str.removeprefix("images/s1/")
    assert back[cols].to_dict("records") == manifest[cols].to_dict("records")


def test_unknown_role_import_registers_no_class(tmp_path, image_factory):
    data = tmp_path / "data"
    result = import_labelme(labelme_source(tmp_path / "src", image_factory), "u1", role="unknown")
    result.change().apply(data)
    manifest = check_data_dir(data)
    assert set(manifest["role"]) == {"unknown"} and set(manifest["class_id"]) == {-1}
    assert set(manifest["class_name"]) == {"apple", "lime"}
    assert len(ClassRegistry.load(data / "classes.json")) == 0
