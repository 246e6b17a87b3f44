"""Real cut-outs: a synthetic image+mask folder always, the ETH-80 subset when present."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from conftest import tiny

from ml.sim import CutoutLibrary, capture_session, load_eth80, render_base_scenes


def _disc_folder(root, n=2):
    """``root/widget/w1/`` with n red discs on blue cloth and their masks."""
    folder = root / "widget" / "w1"
    (folder / "masks").mkdir(parents=True)
    for k in range(n):
        image = np.zeros((64, 64, 3), np.uint8)
        image[:] = (150, 40, 20)  # blue cloth
        mask = np.zeros((64, 64), np.uint8)
        cv2.circle(mask, (32, 32), 20 + k, 255, -1)
        image[mask > 0] = (30, 30, 200)
        cv2.imwrite(str(folder / f"w1-{k}.png"), image)
        cv2.imwrite(str(folder / "masks" / f"w1-{k}.png"), mask)
    return root


def test_library_from_folder_cuts_out_the_mask(tmp_path):
    lib = CutoutLibrary.from_folder(_disc_folder(tmp_path))
    assert lib.classes == ("widget",) and lib.instances() == ("w1",) and len(lib) == 2
    pixels = lib.load(lib.items[0])
    inside = pixels.color[pixels.alpha > 0.99]
    assert inside[:, 2].mean() > 0.7 and inside[:, 0].mean() < 0.2  # red, no blue cloth
    rim = (pixels.alpha > 0.05) & (pixels.alpha < 0.95)
    assert (
        pixels.color[rim][:, 0]
        <= np.maximum(pixels.color[rim][:, 1], pixels.color[rim][:, 2]) * 1.06
    ).all()
    assert abs((pixels.alpha > 0.5).sum() - np.pi * 19**2) < 0.15 * np.pi * 19**2


def test_cutouts_in_a_session_and_in_scenes(tmp_path):
    lib = CutoutLibrary.from_folder(_disc_folder(tmp_path / "lib"))
    sim = tiny()
    s = capture_session(tmp_path / "s", "widget", sim, seed=0, views_per_side=2, cutouts=lib)
    truth = s.ground_truth()
    assert len(truth) == 4 and set(truth.class_name) == {"widget"}
    for row in truth.itertuples():
        image = cv2.imread(str(s.root / row.file))
        crop = image[row.y1 : row.y2, row.x1 : row.x2].astype(int)
        assert (crop[..., 2] - crop[..., 0]).mean() > 60  # the red disc is inside its box
    df = render_base_scenes(tmp_path / "b", ["widget", "apple"], 3, sim, seed=0, cutouts=lib)
    assert df.class_name.value_counts().to_dict() == {"widget": 3, "apple": 3}


def test_eth80_loader(eth80):
    lib = load_eth80(eth80)
    assert set(lib.classes) == {"apple", "car", "cow", "cup", "pear"}
    assert len(lib.instances("cup")) == 5 and len(lib) == 1025
    views = lib.views("cup1")
    assert len(views) == 41
    assert {v.azimuth_deg for v in views} >= {0.0, 90.0, 180.0, 270.0}
    pixels = lib.load(views[0])
    assert (
        pixels.alpha.max() == pytest.approx(1.0, abs=0.01)
        and pixels.color.shape[:2] == pixels.alpha.shape
    )


def test_eth80_capture_session(eth80, tmp_path):
    lib = load_eth80(eth80, categories=["cup"], instances=["cup2"])
    s = capture_session(tmp_path, "cup2", tiny(), seed=0, views_per_side=3, cutouts=lib)
    poses, truth = s.poses(), s.ground_truth()
    assert (poses[poses.side == "front"].azimuth_deg < 180).all()
    assert (poses[poses.side == "back"].azimuth_deg >= 180).all()
    assert len(truth) == 6 and set(truth.class_name) == {"cup"}
    assert ((truth.x2 - truth.x1) > 20).all()
    empty = cv2.imread(str(s.empty_image)).astype(float)
    row = truth.iloc[0]
    view = cv2.imread(str(s.root / row.file)).astype(float)
    assert np.abs(view - empty)[row.y1 : row.y2, row.x1 : row.x2].mean() > 15


def test_eth80_in_base_scenes(eth80, tmp_path):
    lib = load_eth80(eth80, categories=["apple", "cow"])
    df = render_base_scenes(tmp_path, ["apple", "cow", "lemon"], 3, tiny(), seed=0, cutouts=lib)
    assert df.class_name.value_counts().to_dict() == {"apple": 3, "cow": 3, "lemon": 3}
