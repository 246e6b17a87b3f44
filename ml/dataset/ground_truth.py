"""Read a ``ground_truth.csv`` (file, class_name, x1, y1, x2, y2) as a manifest-shaped frame.

The simulator writes such files beside its scenes and capture sessions; they hold the true boxes
for evaluation only. The frame has every manifest column, so ``ml.evaluation.evaluate`` takes it
with ``data_root`` = the CSV's folder.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ml.dataset.schema import COLUMNS

REQUIRED = ("file", "class_name", "x1", "y1", "x2", "y2")


def read_ground_truth(csv_path: str | Path, split: str = "test") -> pd.DataFrame:
    """All rows as known-class boxes of ``split``; ``image`` = the file relative to the CSV."""
    csv_path = Path(csv_path)
    if not csv_path.is_file():
        raise FileNotFoundError(f"{csv_path}: no ground_truth.csv there")
    frame = pd.read_csv(csv_path)
    missing = [c for c in REQUIRED if c not in frame.columns]
    if missing:
        raise ValueError(f"{csv_path}: missing column {missing[0]!r} (needs {', '.join(REQUIRED)})")
    out = pd.DataFrame({
        "image": frame["file"].astype(str),
        "sha256": "",
        "width": frame.get("width", pd.Series(np.nan, index=frame.index)),
        "height": frame.get("height", pd.Series(np.nan, index=frame.index)),
        "class_name": frame["class_name"].astype(str),
        "class_id": -1,
        "role": "known",
        **{c: frame[c].astype(float) for c in ("x1", "y1", "x2", "y2")},
        "box_source": "sim",
        "flags": "",
        "split": split,
        "session": csv_path.parent.name,
        "added_at": "",
    })
    return out[list(COLUMNS)]
