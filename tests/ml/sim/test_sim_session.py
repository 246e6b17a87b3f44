"""Capture sessions: folder layout, poses, truth, the empty reference image, determinism."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
from conftest import tiny, tree_digest

from ml.sim import POSE_COLUMNS, capture_session


def test_layout_poses_and_truth(tmp_path, sim):
    s = capture_session(tmp_path / "s", "apple", sim, seed=0, views_per_side=4)
    assert sorted(p.name for p in s.front_dir.iterdir()) == [f"front_{k:03d}.jpg" for k in range(4)]
    assert sorted(p.name for p in s.back_dir.iterdir()) == [f"back_{k:03d}.jpg" for k in range(4)]
    assert s.empty_image.name == "empty.png" and cv2.imread(str(s.empty_image)).shape == (
        120,
        160,
        3,
    )
    poses = pd.read_csv(s.poses_csv)
    assert list(poses.columns) == list(POSE_COLUMNS)
    assert poses.side.tolist() == ["front"] * 4 + ["back"] * 4
    assert poses.view.tolist() == [0, 1, 2, 3] * 2
    assert poses.file.tolist() == [f"front/front_{k:03d}.jpg" for k in range(4)] + [
        f"back/back_{k:03d}.jpg" for k in range(4)
    ]
    assert poses.azimuth_deg.between(0, 360).all() and poses.elevation_deg.between(45, 90).all()
    assert (poses.scale > 0).all()
    spread = np.sort(poses.azimuth_deg[:4].to_numpy())
    assert np.diff(np.concatenate([spread, [spread[0] + 360]])).max() < 180  # all around
    truth = s.ground_truth()
    assert truth.file.tolist() == poses.file.tolist()
    assert (truth.class_name == "apple").all()
    assert ((truth.x1 >= 0) & (truth.y1 >= 0) & (truth.x2 <= 160) & (truth.y2 <= 120)).all()
    assert len(s.images()) == 8


def test_default_views_and_class_name(tmp_path):
    s = capture_session(tmp_path, "gear", tiny(views_per_side=2), seed=1, class_name="my-gear")
    assert s.views_per_side == 2 and len(s.images()) == 4
    assert set(s.ground_truth().class_name) == {"my-gear"}


def test_session_is_deterministic(tmp_path, sim):
    for name, seed in (("a", 3), ("b", 3), ("c", 4)):
        capture_session(tmp_path / name, "kiwi", sim, seed=seed, views_per_side=2)
    a, b, c = (tree_digest(tmp_path / n) for n in "abc")
    assert a == b
    assert a.keys() == c.keys() and all(a[k] != c[k] for k in a)


def test_empty_image_is_the_same_work_area(tmp_path):
    sim = tiny(exposure_jitter=0.0)
    s = capture_session(tmp_path, "lemon", sim, seed=2, views_per_side=2)
    empty = cv2.imread(str(s.empty_image)).astype(float)
    for row in s.ground_truth().itertuples():
        view = cv2.imread(str(s.root / row.file)).astype(float)
        diff = np.abs(view - empty).mean(axis=2)
        inside = diff[row.y1 : row.y2, row.x1 : row.x2].mean()
        far = np.ones_like(diff, dtype=bool)
        pad_x, pad_y = (row.x2 - row.x1), (row.y2 - row.y1)
        far[max(0, row.y1 - pad_y) : row.y2 + pad_y, max(0, row.x1 - pad_x) : row.x2 + pad_x] = (
            False
        )
        assert inside > 20
        assert diff[far].mean() < 6


def test_views_turn_the_object(tmp_path, sim):
    s = capture_session(tmp_path, "banana", sim, seed=5, views_per_side=3)
    truth = s.ground_truth()
    aspect = ((truth.x2 - truth.x1) / (truth.y2 - truth.y1)).to_numpy()
    assert aspect.max() / aspect.min() > 1.3  # the banana points different ways
