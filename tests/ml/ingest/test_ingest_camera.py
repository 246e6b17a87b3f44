"""capture_from_camera on a real video file written with cv2.VideoWriter, then ingested."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from ingest_helpers import params, textured

from ml.ingest import IngestError, capture_from_camera, ingest_captures

FPS = 10.0


@pytest.fixture
def video(tmp_path):
    """40 frames at 10 fps: a different sharp picture each frame, frame k's index in its corner."""
    path = tmp_path / "cell.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), FPS, (320, 240))
    assert writer.isOpened()
    for k in range(40):
        frame = textured(seed=k)
        cv2.putText(frame, str(k), (10, 40), cv2.FONT_HERSHEY_SIMPLEX, 1.2, (0, 0, 0), 3)
        writer.write(frame)
    writer.release()
    return path


def _frames(path):
    cap = cv2.VideoCapture(str(path))
    out = []
    while True:
        ok, frame = cap.read()
        if not ok:
            return out
        out.append(frame)


def test_frames_every_interval_from_a_video_file_then_ingested(tmp_path, video):
    seen = []
    paths = capture_from_camera(str(video), 6, 0.3, tmp_path / "cam" / "front",
                                progress=lambda d, t: seen.append((d, t)))
    assert [p.name for p in paths] == [f"front_{k:03d}.png" for k in range(6)]
    assert seen[-1] == (6, 6)
    every = _frames(video)
    for k, path in enumerate(paths):  # every 3rd frame (0.3 s at 10 fps), stored losslessly
        assert np.array_equal(cv2.imread(str(path)), every[3 * k])
    result = ingest_captures(tmp_path / "cam", None, tmp_path / "st", tmp_path / "q",
                             params(min_images=6), "c")
    assert result.n_accepted == 6 and result.n_quarantined == 0


def test_a_stream_that_ends_early_gives_what_it_had(tmp_path, video):
    paths = capture_from_camera(video, 100, 0.1, tmp_path / "out")
    assert len(paths) == 40


def test_bad_camera_sources(tmp_path, video):
    with pytest.raises(IngestError, match="no such camera index, video file or URL"):
        capture_from_camera(str(tmp_path / "nope.avi"), 3, 0.1, tmp_path / "a")
    text = tmp_path / "notes.avi"
    text.write_text("not a video")
    with pytest.raises(IngestError, match="cannot be opened|no frame could be read"):
        capture_from_camera(str(text), 3, 0.1, tmp_path / "b")
    with pytest.raises(IngestError, match="cannot be opened|no frame could be read"):
        capture_from_camera(97, 3, 0.0, tmp_path / "c")  # no such camera device
    busy = tmp_path / "busy"
    busy.mkdir()
    (busy / "x.png").write_bytes(b"x")
    with pytest.raises(IngestError, match="is not empty"):
        capture_from_camera(str(video), 3, 0.1, busy)
    with pytest.raises(IngestError, match="frames must be >= 1"):
        capture_from_camera(str(video), 0, 0.1, tmp_path / "d")
    assert not (tmp_path / "a").exists() and not (tmp_path / "b").exists()
