"""Importers on tiny files written here, and on the real fruit-detection (labelme) set."""

from __future__ import annotations

import json

import pytest

from ml.dataset.importers import (
    ImportError_,
    import_coco,
    import_dataset,
    import_labelme,
    import_voc,
    import_yolo,
)
from ml.dataset.manifest import validate

BOX = ["class_name", "x1", "y1", "x2", "y2"]


def boxes(result, image_suffix):
    rows = result.rows[result.rows["image"].str.endswith(image_suffix)]
    return [tuple(r) for r in rows[BOX].itertuples(index=False)]


def test_coco(tmp_path, image_factory):
    image_factory(tmp_path / "imgs" / "a.jpg", 64, 48, seed=1)
    image_factory(tmp_path / "imgs" / "b.png", 32, 32, seed=2)
    coco = {
        "images": [{"id": 7, "file_name": "imgs/a.jpg", "width": 64, "height": 48},
                   {"id": 8, "file_name": "imgs/b.png", "width": 32, "height": 32}],
        "categories": [{"id": 3, "name": "apple"}, {"id": 5, "name": "lime"}],
        "annotations": [
            {"id": 1, "image_id": 7, "category_id": 5, "bbox": [10, 5, 20, 15], "iscrowd": 0},
            {"id": 2, "image_id": 7, "category_id": 3, "bbox": [50, 30, 20, 30]},  # clipped
            {"id": 3, "image_id": 7, "category_id": 3, "bbox": [0, 0, 5, 5], "iscrowd": 1},
        ],
    }
    (tmp_path / "ann.json").write_text(json.dumps(coco))
    result = import_coco(tmp_path / "ann.json", "c1", split="val")
    assert sorted(result.files) == ["images/c1/imgs/a.jpg", "images/c1/imgs/b.png"]
    assert boxes(result, "a.jpg") == [("lime", 10, 5, 30, 20), ("apple", 50, 30, 64, 48)]
    a_rows = result.rows[result.rows["image"].str.endswith("a.jpg")]
    assert list(a_rows["flags"]) == ["", "clipped"]
    b_row = result.rows[result.rows["image"].str.endswith("b.png")].iloc[0]
    assert b_row["role"] == "background" and b_row["width"] == 32
    assert set(result.rows["split"]) == {"val"} and set(result.rows["box_source"]) == {
        "import:coco"}
    assert any("crowd" in s for s in result.skipped)


def test_coco_not_a_coco_file(tmp_path):
    (tmp_path / "ann.json").write_text(json.dumps({"images": []}))
    with pytest.raises(ImportError_, match="not a COCO detection file"):
        import_coco(tmp_path / "ann.json", "c1")


@pytest.mark.parametrize("names_file", ["classes.txt", "data.yaml"])
def test_yolo(tmp_path, image_factory, names_file):
    image_factory(tmp_path / "images" / "train" / "a.jpg", 100, 50, seed=1)
    image_factory(tmp_path / "images" / "val" / "b.jpg", 40, 40, seed=2)
    (tmp_path / "labels" / "train").mkdir(parents=True)
    (tmp_path / "labels" / "train" / "a.txt").write_text(
        "1 0.5 0.5 0.2 0.4\n0 0.1 0.1 0.2 0.2\n7 0.5 0.5 0.1 0.1\n")
    if names_file == "classes.txt":
        (tmp_path / "classes.txt").write_text("apple\nlime\n")
    else:
        (tmp_path / "data.yaml").write_text("names:\n  0: apple\n  1: lime\n")
    result = import_yolo(tmp_path, "y1")
    got = boxes(result, "a.jpg")
    assert got[0] == pytest.approx(("lime", 40.0, 15.0, 60.0, 35.0)) and got[0][0] == "lime"
    assert got[1][0] == "apple" and got[1][1:] == pytest.approx((0.0, 0.0, 20.0, 10.0))
    assert any("class index 7 has no name" in s for s in result.skipped)
    split_of = result.rows.groupby("image")["split"].first().to_dict()
    assert split_of == {"images/y1/images/train/a.jpg": "train",
                        "images/y1/images/val/b.jpg": "val"}
    assert result.rows.set_index("image").loc["images/y1/images/val/b.jpg", "role"] == "background"


def test_yolo_needs_names(tmp_path, image_factory):
    image_factory(tmp_path / "a.jpg")
    with pytest.raises(ImportError_, match="needs class names"):
        import_yolo(tmp_path, "y1")


VOC = """<annotation><filename>{name}</filename>
<size><width>{w}</width><height>{h}</height><depth>3</depth></size>
<object><name>apple</name><difficult>1</difficult>
  <bndbox><xmin>11</xmin><ymin>6</ymin><xmax>30</xmax><ymax>20</ymax></bndbox></object>
<object><name>lime</name>
  <bndbox><xmin>1</xmin><ymin>1</ymin><xmax>64</xmax><ymax>48</ymax></bndbox></object>
</annotation>"""


def test_voc(tmp_path, image_factory):
    image_factory(tmp_path / "JPEGImages" / "a.jpg", 64, 48, seed=1)
    image_factory(tmp_path / "JPEGImages" / "b.jpg", 64, 48, seed=2)
    (tmp_path / "Annotations").mkdir()
    (tmp_path / "Annotations" / "a.xml").write_text(VOC.format(name="a.jpg", w=64, h=48))
    (tmp_path / "Annotations" / "b.xml").write_text(VOC.format(name="b.jpg", w=99, h=48))
    (tmp_path / "Annotations" / "c.xml").write_text("<annotation><filename>")
    result = import_voc(tmp_path, "v1", split="test")
    assert list(result.files) == ["images/v1/JPEGImages/a.jpg"]
    assert boxes(result, "a.jpg") == [("apple", 10, 5, 30, 20), ("lime", 0, 0, 64, 48)]
    assert list(result.rows["flags"]) == ["difficult", ""]
    assert any("b.jpg: annotation says 99x48, image is 64x48" in s for s in result.skipped)
    assert any("c.xml: not a VOC annotation" in s for s in result.skipped)


def labelme_doc(image, shapes, w=64, h=48):
    return {"version": "3.5.0", "shapes": shapes, "imagePath": image, "imageData": None,
            "imageWidth": w, "imageHeight": h}


def rect(label, p, q):
    return {"label": label, "points": [p, q], "shape_type": "rectangle"}


def test_labelme_corners_in_any_order_and_bad_images(tmp_path, image_factory):
    image_factory(tmp_path / "train" / "a.jpg", 64, 48, seed=1)
    image_factory(tmp_path / "test" / "b.jpg", 64, 48, seed=2)
    (tmp_path / "test" / "broken.jpg").write_bytes(b"not an image at all")
    shapes = [rect("apple", [40, 30], [10, 5]),  # bottom-right first
              rect("lime", [50, 2], [60, 12]),
              {"label": "pear", "points": [[1, 1], [9, 1], [5, 9]], "shape_type": "polygon"},
              {"label": "dot", "points": [[3, 3]], "shape_type": "point"}]
    (tmp_path / "train" / "a.json").write_text(json.dumps(labelme_doc("a.jpg", shapes)))
    (tmp_path / "test" / "b.json").write_text(json.dumps(labelme_doc("b.jpg", [
        rect("apple", [60, 40], [30, 20])])))
    (tmp_path / "test" / "broken.json").write_text(json.dumps(labelme_doc("broken.jpg", [])))
    result = import_labelme(tmp_path, "l1")
    assert boxes(result, "a.jpg") == [("apple", 10, 5, 40, 30), ("lime", 50, 2, 60, 12),
                                      ("pear", 1, 1, 9, 9)]
    assert boxes(result, "b.jpg") == [("apple", 30, 20, 60, 40)]
    assert result.rows.groupby("image")["split"].first().to_dict() == {
        "images/l1/test/b.jpg": "test", "images/l1/train/a.jpg": "train"}
    assert any("broken.jpg: cv2 cannot decode the image" in s for s in result.skipped)
    assert any("point shape of 'dot' is not a box" in s for s in result.skipped)
    assert "from_polygon" in set(result.rows["flags"])


def test_labelme_nothing_usable(tmp_path):
    (tmp_path / "x.json").write_text(json.dumps(labelme_doc("missing.jpg", [])))
    with pytest.raises(ImportError_, match="no usable image .*image file not found"):
        import_labelme(tmp_path, "l1")


def test_dispatch_and_session_name(tmp_path):
    with pytest.raises(ImportError_, match="unknown format 'csv'"):
        import_dataset("csv", tmp_path, "s")
    with pytest.raises(ImportError_, match="session '../x'"):
        import_labelme(tmp_path, "../x")


def test_fruit_detection_labelme(shared_data):
    root = shared_data / "fruit-detection"
    if not root.exists():
        pytest.skip(f"real image data not available: {root} is absent")
    result = import_dataset("labelme", root, "fruit")
    images = result.rows.groupby("image")["split"].first()
    assert (images == "train").sum() == 240 and (images == "test").sum() == 60
    assert result.n_images == 300 and result.skipped == []
    assert set(result.rows["role"]) == {"known"}
    assert set(result.rows["class_name"]) == {"apple", "banana", "orange"}
    n_shapes = sum(len(json.loads(p.read_text())["shapes"]) for p in root.rglob("*.json"))
    assert len(result.rows) == n_shapes
    rows = result.rows.assign(class_id=1)  # ids come from the registry at commit time
    validate(rows)  # every box inside its image, x2 > x1, y2 > y1


def test_a_folder_of_pictures_imports_as_background_rows(tmp_path, image_factory):
    image_factory(tmp_path / "shelf" / "a.jpg", 64, 48, seed=1)
    image_factory(tmp_path / "shelf" / "sub" / "b.png", 32, 32, seed=2)
    (tmp_path / "shelf" / "notes.txt").write_text("not a picture")
    result = import_dataset("images", tmp_path / "shelf", "shelf", role="background", split="train")
    validate(result.rows)
    assert sorted(result.files) == ["images/shelf/a.jpg", "images/shelf/sub/b.png"]
    assert (result.rows["role"] == "background").all() and result.rows["x1"].isna().all()
    assert (result.rows["split"] == "train").all()


def test_background_pictures_are_a_folder_and_nothing_else_is_background(tmp_path, image_factory):
    image_factory(tmp_path / "shelf" / "a.jpg", 64, 48, seed=1)
    with pytest.raises(ImportError_, match="role 'known'.*background"):
        import_dataset("images", tmp_path / "shelf", "shelf", role="known")
    with pytest.raises(ImportError_, match="format images"):
        import_dataset("coco", tmp_path / "ann.json", "shelf", role="background")
    (tmp_path / "empty").mkdir()
    with pytest.raises(ImportError_, match="no pictures"):
        import_dataset("images", tmp_path / "empty", "empty", role="background")
