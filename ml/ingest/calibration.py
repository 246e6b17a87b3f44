"""The bad views the ingest thresholds are calibrated against, made from good ones.

``python -m benchmarks.ingest`` measures over many sessions that no good view is refused and
that every synthetic bad one is caught; ``tests/ml/ingest/test_ingest_calibration.py`` pins
the same on a few. A cell whose camera differs can rerun both after changing ``ingest.*``.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from ml.config import IngestParams
from ml.ingest.checks import BadImage, decode, judge, measure, work_copy
from ml.ingest.dedup import DuplicateIndex, fingerprint

# "duplicate": near-copies of a view already in the session (re-encoded, resized, brightened)
BAD_KINDS = ("blurred", "overexposed", "underexposed", "one-colour", "duplicate", "blurred+noise")


def degrade(bgr: np.ndarray, kind: str, rng: np.random.Generator) -> list[np.ndarray]:
    """The bad copies of the BGR view ``bgr`` of one of :data:`BAD_KINDS`."""
    if kind == "blurred":
        return [cv2.GaussianBlur(bgr, (0, 0), 0.01 * max(bgr.shape[:2]))]
    if kind == "blurred+noise":
        blurred = cv2.GaussianBlur(bgr, (0, 0), 0.01 * max(bgr.shape[:2])).astype(np.float32)
        return [np.clip(blurred + rng.normal(0, 3, bgr.shape), 0, 255).astype(np.uint8)]
    if kind == "overexposed":
        return [cv2.convertScaleAbs(bgr, alpha=3.0)]
    if kind == "underexposed":
        return [cv2.convertScaleAbs(bgr, alpha=0.125)]
    if kind == "one-colour":
        flat = np.empty_like(bgr, dtype=np.float32)
        flat[:] = bgr.reshape(-1, 3).mean(axis=0)
        return [np.clip(flat + rng.normal(0, 2, bgr.shape), 0, 255).astype(np.uint8)]
    jpeg70 = cv2.imdecode(cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, 70])[1], cv2.IMREAD_COLOR)
    resized = cv2.resize(bgr, None, fx=0.8, fy=0.8, interpolation=cv2.INTER_AREA)
    return [bgr.copy(), jpeg70, resized, cv2.convertScaleAbs(bgr, alpha=1.0, beta=8)]


def encoded(bgr: np.ndarray, ext: str) -> bytes:
    """``bgr`` as the bytes of a ``.jpg`` (quality 92) or ``.png`` file."""
    args = [cv2.IMWRITE_JPEG_QUALITY, 92] if ext == ".jpg" else []
    return cv2.imencode(ext, bgr, args)[1].tobytes()


def caught(data: bytes, params: IngestParams) -> bool:
    """Whether the image checks refuse the file ``data``."""
    try:
        judge(measure(work_copy(decode(data, params).bgr, params.work_side_px)), params)
    except BadImage:
        return True
    return False


def session_views(folder: Path) -> list[Path]:
    """The views of a capture session folder (``front/`` and ``back/``, or the folder itself),
    the empty work area left out."""
    sides = [folder / "front", folder / "back"] if (folder / "front").is_dir() else [folder]
    return [p for side in sides for p in sorted(side.iterdir()) if p.suffix in (".jpg", ".png")
            and p.name != "empty.png"]


def bad_counts(views: list[Path], params: IngestParams, rng: np.random.Generator) -> dict[str, list[int]]:
    """``{kind: [caught, tried]}`` for the degraded copies of ``views``."""
    counts = {k: [0, 0] for k in BAD_KINDS}
    index = DuplicateIndex(params.duplicate_max_distance, params.duplicate_max_diff)
    originals = [decode(p.read_bytes(), params).bgr for p in views]
    for path, bgr in zip(views, originals, strict=True):
        index.add(path.name, fingerprint(work_copy(bgr, params.work_side_px), path.name))
    for path, bgr in zip(views, originals, strict=True):
        for kind in BAD_KINDS:
            for bad in degrade(bgr, kind, rng):
                data = encoded(bad, path.suffix)
                if kind == "duplicate":
                    work = work_copy(decode(data, params).bgr, params.work_side_px)
                    hit = index.find(fingerprint(work, "new"))
                    ok = hit is not None and hit.split(" (")[0] == f"duplicate of {path.name}"
                else:
                    ok = caught(data, params)
                counts[kind][0] += int(ok)
                counts[kind][1] += 1
    return counts
