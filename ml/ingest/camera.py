"""A camera as a capture source: N frames from an OpenCV ``VideoCapture`` into a folder.

``device`` is a camera index (``0`` or ``"0"``), a video file, or a stream URL. From a live
camera or a stream a frame is taken every ``interval_s`` seconds (the robot moves between
frames); from a video file every ``round(interval_s * fps)``-th frame is taken, with no
waiting. Frames are written losslessly as ``<side>_NNN.png``; the folder then goes through
:func:`ml.ingest.ingest_captures` like any other.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Callable
from pathlib import Path

import cv2

from ml.ingest.errors import IngestError

log = logging.getLogger(__name__)


def _source(device: int | str) -> tuple[int | str, bool]:
    """(what VideoCapture opens, whether it is a file)."""
    if isinstance(device, int) or (isinstance(device, str) and device.strip().isdigit()):
        return int(device), False
    text = str(device)
    if "://" in text:
        return text, False
    if not Path(text).is_file():
        raise IngestError(f"camera {text!r}: no such camera index, video file or URL")
    return text, True


def _open(device: int | str) -> tuple[cv2.VideoCapture, bool]:
    source, is_file = _source(device)
    cap = cv2.VideoCapture(source)
    if not cap.isOpened():
        cap.release()
        raise IngestError(f"camera {device!r}: cannot be opened")
    return cap, is_file


def _next(cap: cv2.VideoCapture, skip: int):
    for _ in range(skip):
        if not cap.grab():
            return None
    ok, frame = cap.read()
    return frame if ok and frame is not None and frame.size else None


def capture_from_camera(
    device: int | str,
    frames: int,
    interval_s: float,
    out_dir: str | Path,
    progress: Callable[[int, int], None] | None = None,
    side: str = "front",
) -> list[Path]:
    """Take ``frames`` frames from ``device`` into ``out_dir`` (new or empty); returns the paths.

    A stream that ends early gives fewer frames (logged); :class:`IngestError` when the source
    cannot be opened, gives no frame at all, ``frames < 1`` or ``out_dir`` holds files.
    """
    if frames < 1:
        raise IngestError(f"camera: frames must be >= 1, not {frames}")
    out = Path(out_dir)
    if out.exists() and any(out.iterdir()):
        raise IngestError(f"camera output folder {str(out)!r}: is not empty")
    cap, is_file = _open(device)
    try:
        fps = cap.get(cv2.CAP_PROP_FPS) or 0.0
        step = max(1, round(interval_s * fps)) if is_file and fps > 0 else 1
        return _take(cap, frames, 0.0 if is_file else interval_s, step, out, side, progress)
    finally:
        cap.release()


def _take(cap, frames: int, wait_s: float, step: int, out: Path, side: str, progress) -> list[Path]:
    created = not out.exists()
    out.mkdir(parents=True, exist_ok=True)
    paths: list[Path] = []
    deadline = time.monotonic()
    for k in range(frames):
        if wait_s > 0:
            time.sleep(max(0.0, deadline - time.monotonic()))
            deadline += wait_s
        frame = _next(cap, step - 1 if k else 0)
        if frame is None:
            break
        path = out / f"{side}_{k:03d}.png"
        cv2.imwrite(str(path), frame)
        paths.append(path)
        if progress is not None:
            progress(k + 1, frames)
    if not paths:
        if created:
            out.rmdir()
        raise IngestError("camera: no frame could be read")
    if len(paths) < frames:
        log.warning("camera: the stream ended after %d of %d frames", len(paths), frames)
    return paths
