"""The datasets of the paper's open-set experiment (Sect. 6), as manifests.

Both builders return a manifest (the registry's columns that the engine reads: ``image``,
``class_name``, ``role``, ``x1..y2``, ``split``; see :mod:`ml.dataset.schema`) and the folder
the ``image`` paths are relative to:

* training: the known classes (role ``known``) + unknown objects trained as background (role
  ``unknown``, no target box: every RoI on them is X_b), as the paper did (20 objects x 2);
* test: the known classes + unknown kinds never seen in training (role ``unknown``, split
  ``test``; their boxes are the unknown ground truth of the open-set metrics). Each test
  unknown row names its set in ``unknown_set`` (its kind, or :data:`REAL_UNKNOWN_SET` for the
  real web photos :func:`add_real_unknowns` appends), so the metrics can be split by set.

Nothing here writes into the workspace's versioned dataset.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from ml.config import SimParams
from ml.dataset.importers import import_labelme
from ml.sim import UNKNOWN_KINDS, render_base_scenes, render_unknown_images

MANIFEST_COLUMNS = ("image", "class_name", "role", "x1", "y1", "x2", "y2", "split")
SIM_KNOWN = ("apple", "tomato", "lime")
SIM_UNSEEN = {"kiwi": 13, "ficus": 18}  # the paper's test set: ficus 18x, kiwi 13x
ETH80_KNOWN = ("apple", "cup", "car")
ETH80_BACKGROUND = "cow"
ETH80_UNSEEN = "pear"  # looks like an apple, as the kiwi does in the paper
REAL_UNKNOWN_SET = "fruit-photos"  # web photos of fruit (fruit-detection), neither sim nor ETH-80


def _rows(gt: pd.DataFrame, role: str, split: str, root: Path | None = None) -> pd.DataFrame:
    frame = pd.DataFrame({
        "image": gt["file"], "class_name": gt["class_name"], "role": role,
        "x1": gt["x1"].astype(float), "y1": gt["y1"].astype(float),
        "x2": gt["x2"].astype(float), "y2": gt["y2"].astype(float), "split": split,
    })
    return frame[list(MANIFEST_COLUMNS)]


def build_sim_open_set(
    out_dir: str | Path,
    sim: SimParams,
    seed: int,
    *,
    known: Sequence[str] = SIM_KNOWN,
    train_instances: int = 60,
    test_instances: int = 30,
    background_kinds: Sequence[str] = UNKNOWN_KINDS[:20],
    background_images: int = 2,
    unseen: dict[str, int] | None = None,
) -> tuple[pd.DataFrame, Path]:
    """Render the simulated experiment into ``out_dir``; ``(manifest, out_dir)``.

    ``train_instances`` / ``test_instances`` boxes per known class; ``background_images`` photos
    of each of ``background_kinds`` (training, as background); ``unseen`` kind -> test photos
    (default: kiwi 13, ficus 18). Deterministic for ``seed``; an existing complete render
    (``manifest.csv``) is reused.
    """
    out_dir = Path(out_dir)
    unseen = dict(SIM_UNSEEN if unseen is None else unseen)
    overlap = set(known) & (set(background_kinds) | set(unseen))
    if overlap or set(background_kinds) & set(unseen):
        raise ValueError(f"known, background and unseen kinds must be disjoint: {sorted(overlap)}")
    done = out_dir / "manifest.csv"
    if done.is_file():
        return _tag_unknown_sets(pd.read_csv(done, keep_default_na=False, na_values=[""])), out_dir
    parts = [
        _rows(render_base_scenes(out_dir, known, train_instances, sim, seed, subdir="images/train",
                                 csv_name="train_gt.csv"), "known", "train"),
        _rows(render_base_scenes(out_dir, known, test_instances, sim, seed + 1, subdir="images/test",
                                 csv_name="test_gt.csv"), "known", "test"),
        _rows(render_unknown_images(out_dir, list(background_kinds), background_images, sim, seed,
                                    subdir="images/background", csv_name="background_gt.csv"),
              "unknown", "train"),
    ]
    for kind, n in unseen.items():
        gt = render_unknown_images(out_dir, [kind], n, sim, seed + 2, subdir="images/unseen",
                                   csv_name=f"unseen_{kind}_gt.csv")
        parts.append(_rows(gt, "unknown", "test"))
    manifest = pd.concat(parts, ignore_index=True)
    manifest.to_csv(done, index=False)
    return _tag_unknown_sets(manifest), out_dir


def _tag_unknown_sets(manifest: pd.DataFrame) -> pd.DataFrame:
    """``unknown_set`` = the kind for test unknown rows, empty for the others."""
    test_unknown = (manifest["split"] == "test") & (manifest["role"] == "unknown")
    return manifest.assign(unknown_set=manifest["class_name"].where(test_unknown, ""))


def add_real_unknowns(manifest: pd.DataFrame, fruit_root: str | Path, known: Sequence[str],
                      *, max_images: int | None = None, split: str = "test") -> pd.DataFrame:
    """``manifest`` + the fruit-detection photos of ``split`` that show none of ``known`` (banana
    and orange for either experiment's classes): ``test`` joins the test as unknowns of set
    :data:`REAL_UNKNOWN_SET`; ``train`` joins the training as background (role ``unknown``, no
    target box), i.e. more unknown kinds to learn "none of the known" from.

    ``fruit_root`` holds ``<split>/*.json`` (labelme). Their ``image`` paths are absolute, so they
    load whatever the manifest's data root is; nothing is copied. ``max_images``: at most this
    many, spread evenly over the files.
    """
    result = import_labelme(Path(fruit_root) / split, "fruit", split=split, role="unknown")
    rows = result.rows.assign(class_name=result.rows["class_name"].str.lower())
    shows_known = rows.groupby("image")["class_name"].transform(lambda n: n.isin(known).any())
    rows = rows[~shows_known]
    images = list(dict.fromkeys(rows["image"]))
    if max_images is not None:  # spread over the files (they are sorted by kind)
        images = images[:: max(1, len(images) // max_images)][:max_images]
    rows = rows[rows["image"].isin(images)]
    if rows.empty:
        raise ValueError(f"{fruit_root}: no {split} photo without {', '.join(known)}")
    real = pd.DataFrame({
        "image": [str(result.files[i].resolve()) for i in rows["image"]],
        "class_name": rows["class_name"].to_numpy(), "role": "unknown",
        **{c: rows[c].astype(float).to_numpy() for c in ("x1", "y1", "x2", "y2")},
        "split": split, "unknown_set": REAL_UNKNOWN_SET if split == "test" else "",
    })
    base = manifest if "unknown_set" in manifest else _tag_unknown_sets(manifest)
    return pd.concat([base, real], ignore_index=True)


def _random_rows(frame: pd.DataFrame, n: int, rng: np.random.Generator) -> pd.DataFrame:
    """``n`` rows of ``frame`` drawn without replacement (all when it has fewer), in file order."""
    if len(frame) <= n:
        return frame
    return frame.iloc[np.sort(rng.choice(len(frame), size=n, replace=False))]


def build_eth80_open_set(
    root: str | Path,
    seed: int,
    *,
    known: Sequence[str] = ETH80_KNOWN,
    background: str = ETH80_BACKGROUND,
    unseen: str = ETH80_UNSEEN,
    train_per_instance: int = 20,
    test_images: int = 14,
    background_images: int = 40,
    unseen_images: int = 20,
) -> tuple[pd.DataFrame, Path]:
    """The real-object experiment on ETH-80 (``root`` = the folder with ``boxes.csv``).

    Known classes: instances 1-4 train (``train_per_instance`` views each), instance 5 test
    (``test_images`` views), so test objects are unseen instances. ``background``:
    ``background_images`` views over all its instances, trained as background. ``unseen``:
    ``unseen_images`` test views. Image paths stay relative to ``root`` (nothing is copied).
    """
    root = Path(root)
    table = root / "boxes.csv"
    if not table.is_file():
        raise FileNotFoundError(f"{table}: ETH-80 boxes.csv not found")
    boxes = pd.read_csv(table)
    names = {*known, background, unseen}
    missing = sorted(names - set(boxes["category"]))
    if missing or len(names) != len(known) + 2:
        raise ValueError(f"ETH-80 categories must be distinct and present; missing: {missing}")
    rng = np.random.default_rng(seed)
    gt = boxes.rename(columns={"image": "file", "category": "class_name", "xmin": "x1",
                               "ymin": "y1", "xmax": "x2", "ymax": "y2"})
    parts = []
    for name in known:
        rows = gt[gt["class_name"] == name]
        test_instance = sorted(rows["instance"].unique())[-1]
        for inst in sorted(rows["instance"].unique()):
            if inst != test_instance:
                parts.append(_rows(_random_rows(rows[rows["instance"] == inst], train_per_instance, rng),
                                   "known", "train"))
        parts.append(_rows(_random_rows(rows[rows["instance"] == test_instance], test_images, rng),
                           "known", "test"))
    parts.append(_rows(_random_rows(gt[gt["class_name"] == background], background_images, rng),
                       "unknown", "train"))
    parts.append(_rows(_random_rows(gt[gt["class_name"] == unseen], unseen_images, rng), "unknown", "test"))
    return _tag_unknown_sets(pd.concat(parts, ignore_index=True)), root


def open_set_data(data: str, out_dir: Path, sim: SimParams, seed: int, eth80_root: Path | None,
                  train_instances: int = 60, test_instances: int = 30,
                  real_unknowns: Path | None = None,
                  background_photos: int = 0) -> tuple[pd.DataFrame, Path]:
    """``(manifest, data_root)`` of the ``sim`` or ``eth80`` experiment; ``real_unknowns``: the
    fruit-detection folder, whose test photos without a known kind join the test as unknowns,
    and ``background_photos`` of its train photos without one the training as background."""
    if data == "sim":
        manifest, root = build_sim_open_set(out_dir, sim, seed, train_instances=train_instances,
                                            test_instances=test_instances)
    elif data == "eth80":
        if eth80_root is None:
            raise ValueError("the eth80 experiment needs the ETH-80 folder (--eth80)")
        manifest, root = build_eth80_open_set(eth80_root, seed)
    else:
        raise ValueError(f"unknown experiment data '{data}' (known: sim, eth80)")
    known = SIM_KNOWN if data == "sim" else ETH80_KNOWN
    if real_unknowns is not None:
        manifest = add_real_unknowns(manifest, real_unknowns, known)
        if background_photos:
            manifest = add_real_unknowns(manifest, real_unknowns, known, split="train",
                                         max_images=background_photos)
    return manifest, root
