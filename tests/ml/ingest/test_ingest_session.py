"""ingest_captures on whole sessions: layouts, poses, the empty work area, the staged session
feeding the labelers, speed."""

from __future__ import annotations

import time
from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
from ingest_helpers import copy_session, params, render_session, tree_digest

from ml.ingest import ACCEPTED_COLUMNS, ingest_captures, ingest_into_workspace
from ml.labeling import make_labeler
from ml.labeling.io import find_images
from ml.sim import POSE_COLUMNS
from ml.workspace import Workspace
from tests.conftest import shared_data


@pytest.fixture(scope="module")
def template(tmp_path_factory) -> Path:
    return render_session(tmp_path_factory.mktemp("tpl") / "session", "kiwi", seed=1)


def test_a_session_root_is_staged_with_poses_and_empty_image(tmp_path, template):
    before = tree_digest(template)
    ws = Workspace(tmp_path / "ws")
    seen = []
    result = ingest_into_workspace(ws, template, None, params(), "kiwi-1",
                                   progress=lambda d, t: seen.append(t))
    assert result.n_accepted == 20 and result.n_quarantined == 0 and result.quarantine is None
    assert seen == [20] * 20 and tree_digest(template) == before
    assert result.staging == ws.staging_dir / "kiwi-1" and not (ws.quarantine_dir / "kiwi-1").exists()
    frame = result.accepted
    assert list(frame.columns[: len(ACCEPTED_COLUMNS)]) == list(ACCEPTED_COLUMNS)
    assert frame["file"].tolist() == [f"front/front_{k:03d}.jpg" for k in range(10)] + [
        f"back/back_{k:03d}.jpg" for k in range(10)]
    poses = pd.read_csv(template / "poses.csv")
    assert frame["azimuth_deg"].tolist() == poses["azimuth_deg"].tolist()
    assert set(POSE_COLUMNS) - {"file", "side"} <= set(frame.columns) and "pose_side" in frame
    staged_poses = pd.read_csv(result.staging / "poses.csv")
    assert staged_poses["file"].tolist() == frame["file"].tolist()
    assert (result.staging / "accepted.csv").is_file() and result.poses is not None
    assert result.empty_image == result.staging / "empty.png"
    assert cv2.imread(str(result.empty_image)).shape == (432, 576, 3)
    for row in frame.itertuples():
        assert Path(row.path).is_file() and row.width == 576 and row.height == 432


def test_front_and_back_folders_given_apart(tmp_path, template):
    result = ingest_captures(template / "front", template / "back", tmp_path / "st", tmp_path / "q",
                             params(), "s")
    assert result.accepted["side"].value_counts().to_dict() == {"front": 10, "back": 10}
    assert result.empty_image is not None and "azimuth_deg" in result.accepted  # found beside front/


def test_a_side_folder_alone_needs_no_manifest(tmp_path, template):
    folder = tmp_path / "views"
    folder.mkdir()
    for path in sorted((template / "front").iterdir()):
        (folder / path.name).write_bytes(path.read_bytes())
    result = ingest_captures(folder, None, tmp_path / "st", tmp_path / "q", params(min_images=10), "s")
    assert result.n_accepted == 10 and result.poses is None and result.empty_image is None
    assert "view" not in result.accepted.columns


def test_poses_match_by_file_name_and_a_broken_manifest_is_a_warning(tmp_path, template):
    session = copy_session(template, tmp_path / "c")
    poses = pd.read_csv(session / "poses.csv")
    poses["file"] = poses["file"].map(lambda f: Path(f).name)
    poses.to_csv(session / "poses.csv", index=False)
    result = ingest_captures(session, None, tmp_path / "st", tmp_path / "q", params(), "a")
    assert result.accepted["view"].notna().all() and not result.warnings
    (session / "poses.csv").write_bytes(b"\xff\xfe\x00garbage\x00")
    result = ingest_captures(session, None, tmp_path / "st", tmp_path / "q", params(), "b")
    assert result.n_accepted == 20 and "view" not in result.accepted
    assert any("capture manifest" in w or "no 'file' column" in w for w in result.warnings)


def test_a_bad_empty_image_is_quarantined_and_labelling_goes_on(tmp_path, template):
    session = copy_session(template, tmp_path / "c")
    (session / "empty.png").write_bytes(b"not a png")
    result = ingest_captures(session, None, tmp_path / "st", tmp_path / "q", params(), "s")
    assert result.empty_image is None and result.n_accepted == 20
    assert result.quarantined["file"].tolist() == ["empty.png"]
    assert any("labelling goes on without it" in w for w in result.warnings)


def test_the_staged_session_feeds_the_background_labeler(tmp_path, template):
    result = ingest_captures(template, None, tmp_path / "st", tmp_path / "q", params(), "s")
    assert find_images(result.staging) == sorted(result.images)
    truth = pd.read_csv(template / "ground_truth.csv").set_index("file")
    labels = make_labeler(None, "background").label(result.images[:3], result.empty_image)
    for row, label in zip(result.accepted.itertuples(), labels, strict=False):
        x1, y1, x2, y2 = truth.loc[row.name, ["x1", "y1", "x2", "y2"]]
        bx1, by1, bx2, by2 = label.box
        inter = max(0, min(x2, bx2) - max(x1, bx1)) * max(0, min(y2, by2) - max(y1, by1))
        union = (x2 - x1) * (y2 - y1) + (bx2 - bx1) * (by2 - by1) - inter
        assert inter / union > 0.7


def test_sixty_views_ingest_well_under_two_seconds(tmp_path, template):
    session = tmp_path / "s60"
    for side in ("front", "back"):  # 60 distinct real views: each view as taken and mirrored twice
        (session / side).mkdir(parents=True)
        for k, path in enumerate(sorted((template / side).iterdir())):
            view = cv2.imread(str(path))
            for m, image in enumerate((view, cv2.flip(view, 1), cv2.flip(view, 0))):
                cv2.imwrite(str(session / side / f"{side}_{m}{k:02d}.jpg"), image)
    ingest_captures(template, None, tmp_path / "warm", tmp_path / "q", params(), "warm")  # imports
    t0 = time.perf_counter()
    result = ingest_captures(session, None, tmp_path / "st", tmp_path / "q", params(), "s")
    seconds = time.perf_counter() - t0
    assert result.n_accepted == 60 and seconds < 2.0, (seconds, result.quarantined.reason.tolist())


def test_an_eth80_instance_folder_is_a_session_with_its_masks_ignored(tmp_path):
    folder = shared_data("eth80", "cup", "cup1")
    result = ingest_captures(folder, None, tmp_path / "st", tmp_path / "q", params(), "cup1")
    assert result.n_accepted == 41 and result.n_quarantined == 0
    assert result.ignored == ["masks/"] and set(result.accepted["format"]) == {"PNG"}
    first = cv2.imread(result.images[0])
    assert np.array_equal(first, cv2.imread(str(folder / result.accepted["name"][0])))  # lossless
