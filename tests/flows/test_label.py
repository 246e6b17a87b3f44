"""``label_folder``: what ``objreg label DIR --out boxes.csv`` runs."""

import cv2
import pandas as pd
import pytest

from flows.label import label_folder
from ml.labeling import BOXES_COLUMNS


def test_labels_a_capture_session_folder(sim_sessions, tmp_path):
    session = sim_sessions["orange"]
    out = tmp_path / "out" / "boxes.csv"
    line = label_folder(None, str(session.root), str(out), None, None)
    assert "\n" not in line and "labelled 6 images with background against empty.png" in line
    boxes = pd.read_csv(out)
    assert tuple(boxes.columns) == BOXES_COLUMNS
    assert sorted(boxes["file"]) == sorted(p.relative_to(session.root).as_posix()
                                           for p in session.images())
    assert boxes[["x1", "y1", "x2", "y2"]].notna().all().all()
    sheet = out.with_name("boxes_contact_sheet.jpg")
    assert cv2.imread(str(sheet)) is not None


def test_other_labeler_and_sheet_path(sim_sessions, tmp_path):
    session = sim_sessions["mug"]
    sheet = tmp_path / "mug.png"
    line = label_folder(None, str(session.root), str(tmp_path / "b.csv"), "classical", str(sheet))
    assert "with classical" in line and sheet.is_file()


def test_bad_input_is_one_clear_line(tmp_path):
    with pytest.raises(FileNotFoundError, match="no such folder"):
        label_folder(None, str(tmp_path / "missing"), str(tmp_path / "b.csv"), None, None)
    (tmp_path / "empty").mkdir()
    (tmp_path / "empty" / "notes.txt").write_text("no pictures here")
    with pytest.raises(ValueError, match="no images"):
        label_folder(None, str(tmp_path / "empty"), str(tmp_path / "b.csv"), None, None)
    with pytest.raises(ValueError, match="unknown labeler"):
        label_folder(None, str(tmp_path), str(tmp_path / "b.csv"), "magic", None)
