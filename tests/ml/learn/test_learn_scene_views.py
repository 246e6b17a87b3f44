import hashlib
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest

from ml.learn.scene_views import scene_scale_views, zoom_factors

WORK_AREA = (235, 240, 245)  # BGR


def _view(folder: Path, name: str, box: tuple[int, int, int, int]) -> dict:
    """A 200x160 picture of the work area with a red square at ``box``, and its manifest row."""
    image = np.full((160, 200, 3), WORK_AREA, np.uint8)
    x1, y1, x2, y2 = box
    cv2.rectangle(image, (x1, y1), (x2 - 1, y2 - 1), (0, 0, 255), -1)
    cv2.imwrite(str(folder / name), image)
    return {"image": name, "sha256": hashlib.sha256((folder / name).read_bytes()).hexdigest(),
            "class_name": "new", "role": "known", "x1": x1, "y1": y1, "x2": x2, "y2": y2,
            "width": 200, "height": 160}


def _manifest(data: Path) -> pd.DataFrame:
    """Close-up views of ``new`` (an 80 px square: half the short side), 2 held out; old classes
    whose boxes are 20 and 40 px (an eighth and a quarter of the short side)."""
    rows = [{**_view(data, f"new{i}.png", (40 + i, 40, 120 + i, 120)), "split": "test" if i < 2 else "train"}
            for i in range(6)]
    old = [{"image": f"old{c}{i}.png", "sha256": f"{c}{i}", "class_name": c, "role": "known",
            "split": "train", "x1": 0, "y1": 0, "x2": side, "y2": side, "width": 200, "height": 160}
           for c, side in (("small", 20), ("large", 40)) for i in range(5)]
    return pd.DataFrame(rows + old)


def test_factors_spread_geometrically_over_the_range():
    assert zoom_factors(3, (1.0, 8.0)) == pytest.approx([8 ** (1 / 6), 8 ** 0.5, 8 ** (5 / 6)])
    assert zoom_factors(1, (2.0, 2.0)) == pytest.approx([2.0])


def test_held_out_views_are_zoomed_out_to_the_old_classes_sizes_with_their_boxes(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    manifest = _manifest(data)
    before = sorted(p.name for p in data.iterdir())
    gate = [*manifest.loc[manifest["split"] == "test", "image"], "new5.png"]  # a train view too
    zoomed = scene_scale_views(manifest, gate, ["new"], ["small", "large"], data, tmp_path / "views")
    # one copy of each held-out gate view; range: 80/40 = 2 up to 80/20 * 1.2 = 4.8
    assert len(zoomed) == 2
    factors = zoom_factors(2, (2.0, 4.8))
    for (_, row), factor in zip(zoomed.iterrows(), factors, strict=True):
        path = Path(row["image"])
        assert path.is_absolute() and path.parent == (tmp_path / "views").resolve()
        assert row["sha256"] == hashlib.sha256(path.read_bytes()).hexdigest()
        side = row["x2"] - row["x1"]
        assert side == pytest.approx(80 / factor, abs=1.0)
        image = cv2.imread(str(path))
        assert image.shape == (160, 200, 3)
        x1, y1, x2, y2 = (int(round(row[k])) for k in ("x1", "y1", "x2", "y2"))
        inside = image[y1 + 2:y2 - 2, x1 + 2:x2 - 2].reshape(-1, 3).mean(axis=0)
        assert inside[2] > 200 and inside[0] < 60  # the red square is where its box says
        outside = np.ones(image.shape[:2], bool)
        outside[max(y1 - 3, 0):y2 + 3, max(x1 - 3, 0):x2 + 3] = False
        assert np.abs(image[outside].astype(float) - WORK_AREA).max() < 25  # the work area around it
    assert sorted(p.name for p in data.iterdir()) == before  # nothing written into data/


def test_views_at_scene_scale_get_no_copies(tmp_path):
    data = tmp_path / "data"
    data.mkdir()
    manifest = _manifest(data)
    manifest.loc[manifest["class_name"] != "new", ["x2", "y2"]] = 80.0  # the old classes as big
    assert scene_scale_views(manifest, list(manifest["image"]), ["new"], ["small", "large"], data,
                             tmp_path / "views").empty
    assert not (tmp_path / "views").exists()


def test_held_out_views_of_one_stem_each_get_a_copy(tmp_path):
    """Capture sessions of a class can all hold ``view.png``; in a narrow zoom range (2.0-2.4
    here: the old classes both 40 px) 60 views' factors agree to two decimals, so a copy named
    by stem and factor alone would overwrite another's."""
    data = tmp_path / "data"
    data.mkdir()
    manifest = _manifest(data)
    manifest.loc[manifest["class_name"] == "small", ["x2", "y2"]] = 40.0
    sessions = [f"s{i:02d}" for i in range(60)]
    for session in sessions:
        (data / session).mkdir()
    twins = [{**_view(data, f"{s}/view.png", (40, 40, 120, 120)), "split": "test"} for s in sessions]
    manifest = pd.concat([manifest, pd.DataFrame(twins)], ignore_index=True)
    zoomed = scene_scale_views(manifest, [f"{s}/view.png" for s in sessions], ["new"],
                               ["small", "large"], data, tmp_path / "views")
    assert len(zoomed) == 60 and zoomed["image"].nunique() == 60
    assert len(list((tmp_path / "views").iterdir())) == 60
