"""The seed dataset ``objreg init`` generates: simulated base scenes + unknown objects.

It stands for the hand-labelled base data of the paper (each base class ~150-200 times) plus the
unknown objects trained as background (the paper: 20 objects, 2 images each). It is byte-for-byte
deterministic for ``SeedParams`` + ``SimParams`` on one software stack, which is why the
repository can commit its ``data.dvc``: ``objreg init`` on a fresh clone regenerates exactly
those files and ``dvc status`` is clean afterwards.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd

from ml.config import SeedParams, SimParams
from ml.dataset.change import DataChange
from ml.dataset.fsutil import sha256_file
from ml.dataset.manifest import make_rows, rows_frame
from ml.progress import ProgressFn
from ml.sim import UNKNOWN_KINDS, render_base_scenes, render_unknown_images

SESSION = "seed"
# A fixed time, so that the manifest (and with it the data version) is reproducible.
SEED_ADDED_AT = "2026-01-01T00:00:00+00:00"


def _test_images(files: list[str], fraction: float, seed: int) -> set[str]:
    rng = np.random.default_rng([seed, 7])
    n_test = int(round(fraction * len(files)))
    return {files[i] for i in rng.permutation(len(files))[:n_test]}


def _rows(truth: pd.DataFrame, split_of: dict[str, str], role: str) -> list[dict]:
    rows: list[dict] = []
    for file, boxes in truth.groupby("file", sort=False):
        first = boxes.iloc[0]
        rows += make_rows(
            f"images/{SESSION}/{file}",
            sha256="",  # filled in by seed_change once the file exists
            width=int(first["width"]),
            height=int(first["height"]),
            boxes=[{**b, "role": role} for b in boxes.to_dict("records")],
            split=split_of[file],
            session=SESSION,
            box_source="sim",
            added_at=SEED_ADDED_AT,
        )
    return rows


def seed_change(
    staging: Path, seed: SeedParams, sim: SimParams, progress: ProgressFn | None = None
) -> DataChange:
    """Render the seed into ``staging`` and describe it as one :class:`DataChange`.

    Base scenes are split train/test by image (``seed.test_fraction``); unknown-object images
    are all training data with ``role="unknown"``.
    """
    staging = Path(staging)
    base = render_base_scenes(staging, seed.classes, seed.instances_per_class, sim, seed.seed,
                              image_format=seed.image_format, jpeg_quality=seed.jpeg_quality,
                              progress=progress, subdir="base")
    kinds = list(UNKNOWN_KINDS[: seed.unknown_kinds])
    unknown = render_unknown_images(staging, kinds, seed.unknown_images_per_kind, sim,
                                    seed.seed + 1, image_format=seed.image_format,
                                    jpeg_quality=seed.jpeg_quality, subdir="unknown") if kinds and \
        seed.unknown_images_per_kind else base.iloc[:0]
    base_files = list(dict.fromkeys(base["file"]))
    test = _test_images(base_files, seed.test_fraction, seed.seed)
    split_of = {f: ("test" if f in test else "train") for f in base_files}
    split_of.update(dict.fromkeys(unknown["file"], "train"))
    rows = rows_frame(_rows(base, split_of, "known") + _rows(unknown, split_of, "unknown"))
    prefix = f"images/{SESSION}/"
    files = {image: staging / image.removeprefix(prefix) for image in dict.fromkeys(rows["image"])}
    rows["sha256"] = rows["image"].map({image: sha256_file(src) for image, src in files.items()})
    return DataChange(add_files=files, add_rows=rows, add_classes=list(seed.classes),
                      added_at=SEED_ADDED_AT)
