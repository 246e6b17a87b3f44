"""Pictures inside Prefect markdown artifacts (the run page shows them inline)."""

from __future__ import annotations

import base64
from pathlib import Path

import cv2

ARTIFACT_WIDTH = 1200  # px: a picture embedded in an artifact is shrunk to this


def image_markdown(path: Path, alt: str) -> str:
    """``![alt](data:image/jpeg;base64,...)`` of the picture at ``path`` (at most
    :data:`ARTIFACT_WIDTH` wide, JPEG quality 75); "" when it cannot be read."""
    image = cv2.imread(str(path))
    if image is None:
        return ""
    if image.shape[1] > ARTIFACT_WIDTH:
        scale = ARTIFACT_WIDTH / image.shape[1]
        image = cv2.resize(image, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA)
    ok, buf = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, 75])
    return f"![{alt}](data:image/jpeg;base64,{base64.b64encode(buf.tobytes()).decode('ascii')})" if ok else ""


def detections_markdown(sheet: Path, title: str, n_images: int, score_threshold: float) -> str:
    """The markdown of a detections-sheet artifact: what it shows, then the picture inline."""
    return "\n".join([f"# {title}", "", f"{n_images} pictures, detections at score >= "
                      f"{score_threshold:g}. Sheet: `{sheet}`", "", image_markdown(sheet, "detections")])
