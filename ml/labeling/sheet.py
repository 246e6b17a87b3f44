"""Contact sheet: every labelled image as a thumbnail with its box, in one picture.

Green box = accepted, red box + flag text = flagged, thin grey boxes = the raw candidates
(before merging), a thin purple box = a known object the champion named beside the new one (a
mixed capture, with its class), an optional blue box = a true box (benchmarks). People would rather look than
read: the sheet is what an operator checks before a session's labels go into training.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import cv2
import numpy as np

from ml.grid import tile_grid
from ml.labeling.types import Box, LabelResult, read_bgr

GREEN = (60, 200, 60)
RED = (40, 40, 230)
GREY = (160, 160, 160)
BLUE = (230, 140, 30)
PURPLE = (170, 60, 170)
_CAPTION_PX = 30
_HEADER_PX = 26  # the title's strip above the grid
_GAP = 4  # px between tiles and around them
_PAPER = 235  # the sheet's light grey
_FONT = cv2.FONT_HERSHEY_SIMPLEX


def _scaled(box: Box, s: float) -> tuple[tuple[int, int], tuple[int, int]]:
    return (round(box[0] * s), round(box[1] * s)), (round(box[2] * s) - 1, round(box[3] * s) - 1)


def _fit_text(text: str, width: int, scale: float) -> str:
    """``text`` cut (ending in "~") until it fits ``width`` pixels."""
    if cv2.getTextSize(text, _FONT, scale, 1)[0][0] <= width - 4:
        return text
    while len(text) > 1 and cv2.getTextSize(text + "~", _FONT, scale, 1)[0][0] > width - 4:
        text = text[:-1]
    return text + "~"


def tile(result: LabelResult, thumb: int, truth: Box | None = None) -> np.ndarray:
    """One thumbnail (``thumb`` px on its long side) with boxes and a two-line caption."""
    image = read_bgr(result.image)
    h, w = image.shape[:2]
    s = thumb / float(max(h, w))
    small = cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))),
                       interpolation=cv2.INTER_AREA)
    canvas = np.full((thumb + _CAPTION_PX, thumb, 3), 255, np.uint8)
    canvas[: small.shape[0], : small.shape[1]] = small
    for raw in result.raw_boxes:
        p1, p2 = _scaled(raw, s)
        cv2.rectangle(canvas, p1, p2, GREY, 1)
    if truth is not None:
        p1, p2 = _scaled(truth, s)
        cv2.rectangle(canvas, p1, p2, BLUE, 1)
    for box, name in result.known_objects:
        p1, p2 = _scaled(box, s)
        cv2.rectangle(canvas, p1, p2, PURPLE, 1)
        cv2.putText(canvas, name, (p1[0] + 2, p1[1] + 10), _FONT, 0.33, PURPLE, 1, cv2.LINE_AA)
    colour = GREEN if result.ok else RED
    for box in result.boxes:
        p1, p2 = _scaled(box, s)
        cv2.rectangle(canvas, p1, p2, colour, 2)
    font = 0.36
    name = _fit_text(f"{result.confidence:.2f} {result.image.name}", thumb, font)
    cv2.putText(canvas, name, (2, thumb + 11), _FONT, font, (40, 40, 40), 1, cv2.LINE_AA)
    status = result.flags_text or "ok"
    cv2.putText(canvas, _fit_text(status, thumb, font), (2, thumb + 25), _FONT, font, colour, 1,
                cv2.LINE_AA)
    return canvas


def contact_sheet(
    results: Sequence[LabelResult],
    out_path: str | Path,
    columns: int = 8,
    thumb: int = 160,
    truth: Mapping[str, Box] | None = None,
    title: str | None = None,
) -> Path:
    """Write a grid of the labelled images (``columns`` wide, ``thumb`` px tiles) to
    ``out_path`` (.png or .jpg); returns the path. ``truth`` (image path -> box) adds the true
    boxes in blue."""
    if not results:
        raise ValueError("contact sheet: no results to draw")
    out_path = Path(out_path)
    if out_path.suffix.lower() not in (".png", ".jpg", ".jpeg"):
        raise ValueError(f"{out_path}: a contact sheet is written as .png or .jpg")
    columns = max(1, min(columns, len(results)))
    tiles = []
    for result in results:
        box = None
        if truth is not None:
            box = truth.get(str(result.image), truth.get(result.image.name))
        tiles.append(tile(result, thumb, box))
    sheet = tile_grid(tiles, columns, gap=_GAP, fill=_PAPER)
    if title:
        header = np.full((_HEADER_PX, sheet.shape[1], 3), _PAPER, np.uint8)
        cv2.putText(header, _fit_text(title, sheet.shape[1], 0.55), (_GAP, 18), _FONT, 0.55,
                    (30, 30, 30), 1, cv2.LINE_AA)
        sheet = np.vstack([header, sheet])
    out_path.parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_path), sheet):
        raise OSError(f"{out_path}: could not write the contact sheet")
    return out_path


def sheet_size(n: int, columns: int = 8, thumb: int = 160, title: bool = False) -> tuple[int, int]:
    """(width, height) in pixels of the sheet :func:`contact_sheet` draws for ``n`` results."""
    columns = max(1, min(columns, n))
    rows = math.ceil(n / columns)
    return (columns * (thumb + _GAP) + _GAP,
            (_HEADER_PX if title else 0) + rows * (thumb + _CAPTION_PX + _GAP) + _GAP)
