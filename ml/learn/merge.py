"""Merging a new object's labelled views with the old data (paper Sect. 3.2, against forgetting).

Three pure steps, each on manifest frames (``ml.dataset.schema``):

- :func:`holdout_views` keeps some views of the new object for evaluation (``split = test``),
  spread evenly over the session so the held-out poses lie between trained ones;
- :func:`training_manifest` picks what one registration trains on: the new object's training
  views, the old classes' replay (all / a memory / none) and the unknown-object and background
  pictures (always: they teach "not an object");
- :func:`balance_repeats` says how often the new images repeat per epoch so they make
  ``new_share`` of it (a balanced sampler, in whole repeats, so it is exact and seed-free);
- :func:`session_change` turns a labelled capture session into one :class:`DataChange`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from pathlib import Path

import pandas as pd

from ml.dataset.change import DataChange
from ml.dataset.schema import IMAGES_DIR


def holdout_views(images: Sequence[str], fraction: float) -> set[str]:
    """Every ``1/fraction``-th image of ``images`` (in capture order), at least 1 when
    ``fraction > 0`` and there are 2 or more; never all of them."""
    n = len(images)
    if fraction <= 0 or n < 2:
        return set()
    count = min(n - 1, max(1, round(n * fraction)))
    step = n / count
    return {images[min(n - 1, int(step * i + step / 2))] for i in range(count)}


def training_manifest(
    manifest: pd.DataFrame,
    new_classes: Iterable[str],
    replay: str,
    replay_images: Iterable[str] = (),
) -> pd.DataFrame:
    """The train-split rows one registration trains on.

    Args:
        manifest: the whole (merged) manifest.
        new_classes: the classes being learned now (all their train images are used).
        replay: ``all`` (every old train image), ``memory`` (only ``replay_images``) or ``none``
            (naive fine-tuning: the old classes are not shown again).
        replay_images: data-relative image paths of the replay memory.
    Returns:
        Rows of the manifest (all rows of each chosen image, so a replayed scene keeps every box).
    """
    train = manifest[manifest["split"] == "train"]
    new = set(new_classes)
    known = train[train["role"] == "known"]
    new_images = set(known.loc[known["class_name"].isin(new), "image"])
    negatives = set(negative_images(manifest))
    if replay == "all":
        old_images = set(known["image"]) - new_images
    elif replay == "memory":
        old_images = set(replay_images) - new_images
    elif replay == "none":
        old_images = set()
    else:
        raise ValueError(f"unknown replay {replay!r} (all, memory, none)")
    keep = new_images | old_images | (negatives if replay != "none" else set())
    return train[train["image"].isin(keep)]


def negative_images(manifest: pd.DataFrame) -> list[str]:
    """The train pictures that show no known object (unknown objects, empty backgrounds): every
    registration replays them all, as the new class's negatives."""
    train = manifest[manifest["split"] == "train"]
    known = set(train.loc[train["role"] == "known", "image"])
    return sorted(set(train.loc[train["role"] != "known", "image"]) - known)


def balance_repeats(n_new: int, n_other: int, new_share: float) -> int:
    """How many times each new image is listed per epoch so that new images make about
    ``new_share`` of it: ``ceil(share / (1 - share) * n_other / n_new)``, at least 1."""
    if n_new <= 0:
        raise ValueError("no new images to balance")
    if not 0 < new_share < 1:
        raise ValueError(f"new_share must be in (0, 1), got {new_share}")
    return max(1, math.ceil(new_share / (1 - new_share) * n_other / n_new))


def session_change(
    results: Sequence,
    label: str,
    session: str,
    labeler: str,
    holdout_fraction: float,
    staging: Path,
    new_class: bool,
) -> tuple[DataChange, dict[str, int]]:
    """The dataset change that adds one labelled capture session.

    Args:
        results: :class:`ml.labeling.LabelResult` of the accepted views (capture order), their
            ``image`` inside ``staging``.
        label: the object's class name.
        session: the session id; images go to ``data/images/<session>/<path in staging>``.
        labeler: the labeler's name (rows get ``box_source = auto:<labeler>``).
        holdout_fraction: share of views kept as ``split = test`` (see :func:`holdout_views`).
        staging: the folder the accepted views were normalised into.
        new_class: register ``label`` as a class (False: add views to an existing class).
    Returns:
        ``(change, counts)`` with counts ``train`` / ``test`` images.
    """
    from ml.dataset.manifest import rows_frame
    from ml.labeling import manifest_rows

    staging = Path(staging)
    labelled = [r for r in results if r.box is not None]
    dest = {str(r.image): f"{IMAGES_DIR}/{session}/{Path(r.image).relative_to(staging).as_posix()}"
            for r in labelled}
    held = holdout_views([str(r.image) for r in labelled], holdout_fraction)
    rows = []
    for split in ("train", "test"):
        part = [r for r in labelled if (str(r.image) in held) == (split == "test")]
        rows += manifest_rows(part, label, labeler, session, split,
                              image_path=lambda r: dest[str(r.image)])
    change = DataChange(
        add_files={d: Path(s) for s, d in dest.items()},
        add_rows=rows_frame(rows),
        add_classes=[label] if new_class else [],
    )
    return change, {"train": len(labelled) - len(held), "test": len(held)}


def quarantine_flagged(results: Sequence, folder: Path) -> Path:
    """Copy flagged views into the session's quarantine ``folder`` and append them to its
    ``reasons.csv`` (file, reason, check, side, source, copy); returns the CSV."""
    from ml.dataset.fsutil import atomic_copy, atomic_write_text

    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    csv = folder / "reasons.csv"
    old = pd.read_csv(csv) if csv.is_file() else pd.DataFrame()
    rows = []
    for r in results:
        copy = folder / f"flagged_{Path(r.image).parent.name}_{Path(r.image).name}"
        atomic_copy(Path(r.image), copy)
        rows.append({"file": Path(r.image).name, "reason": f"label: {r.flags_text}", "check": "label",
                     "side": Path(r.image).parent.name, "source": str(r.image), "copy": copy.name})
    atomic_write_text(csv, pd.concat([old, pd.DataFrame(rows)], ignore_index=True).to_csv(index=False))
    return csv
