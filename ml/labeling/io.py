"""Labels on disk: ``boxes.csv`` (file, x1, y1, x2, y2, confidence, flags) and manifest rows."""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

import pandas as pd

from ml.dataset.fsutil import sha256_file
from ml.labeling.types import Box, LabelResult

BOXES_COLUMNS: tuple[str, ...] = ("file", "x1", "y1", "x2", "y2", "confidence", "flags")
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")


def find_images(folder: str | Path) -> list[Path]:
    """The images in ``folder`` and its subfolders (sorted; a capture session's ``front/`` and
    ``back/``), without ``empty.png``, contact sheets and anything under a ``masks/`` folder."""
    folder = Path(folder)
    return sorted(
        p for p in folder.rglob("*")
        if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and p.name != "empty.png"
        and not p.stem.endswith("contact_sheet")
        and "masks" not in p.relative_to(folder).parts[:-1]
    )


def results_frame(results: Sequence[LabelResult], root: str | Path | None = None) -> pd.DataFrame:
    """One row per image; ``file`` relative to ``root`` (POSIX) when given; no box -> empty."""
    rows = []
    for r in results:
        file = Path(r.image)
        if root is not None:
            try:
                file = file.relative_to(root)
            except ValueError:
                pass
        box = r.box if r.box is not None else (None, None, None, None)
        rows.append({"file": file.as_posix(), "x1": box[0], "y1": box[1], "x2": box[2],
                     "y2": box[3], "confidence": round(r.confidence, 4), "flags": r.flags_text})
    frame = pd.DataFrame(rows, columns=list(BOXES_COLUMNS))
    for c in ("x1", "y1", "x2", "y2"):
        frame[c] = frame[c].astype("Int64")
    return frame


def write_boxes_csv(results: Sequence[LabelResult], out_csv: str | Path,
                    root: str | Path | None = None) -> Path:
    """Write ``boxes.csv``; returns its path."""
    out_csv = Path(out_csv)
    out_csv.parent.mkdir(parents=True, exist_ok=True)
    results_frame(results, root).to_csv(out_csv, index=False)
    return out_csv


def manifest_rows(
    results: Sequence[LabelResult],
    class_name: str,
    labeler: str,
    session: str,
    split: str,
    image_path: Any = None,
) -> list[dict[str, Any]]:
    """Manifest rows (``ml.dataset.schema``) for labelled images: a ``class_name`` box for each
    of the result's :attr:`~ml.labeling.types.LabelResult.boxes` (``box_source``
    ``auto:<labeler>``, the flags joined by ";"), and one for each known object the champion
    recognised beside it (its own class, ``box_source`` ``auto:champion``).
    ``image_path(result) -> str`` gives the path under ``data/`` (default: the file name).
    Images without a box are left out (a capture of an object with no box is no background
    picture)."""
    from ml.dataset.manifest import make_rows

    rows: list[dict[str, Any]] = []
    for r in results:
        if r.box is None:
            continue
        rel = image_path(r) if image_path is not None else Path(r.image).name
        digest = sha256_file(Path(r.image))
        new = [_box_row(class_name, box, r.flags_text) for box in r.boxes]
        rows += make_rows(rel, digest, r.width, r.height, new, split=split, session=session,
                          box_source=f"auto:{labeler}")
        if r.known_objects:
            known = [_box_row(name, box, "") for box, name in r.known_objects]
            rows += make_rows(rel, digest, r.width, r.height, known, split=split, session=session,
                              box_source="auto:champion")
    return rows


def _box_row(class_name: str, box: Box, flags: str) -> dict[str, Any]:
    x1, y1, x2, y2 = box
    return {"class_name": class_name, "x1": x1, "y1": y1, "x2": x2, "y2": y2, "flags": flags}
