"""The images a registration is judged on (the gates themselves are :mod:`ml.gates`).

Old classes are judged on a bounded, deterministic subset of the test split (``per_class``
images of each class, lowest sha256 first) so that a registration's evaluation takes seconds.
Champion and candidate are scored on the very same images; the champion's detections are cached
per model version (:class:`ml.learn.predictions.PredictionCache`), so only the images it has not
seen yet (the new object's held-out views) cost it an inference.
"""

from __future__ import annotations

from collections.abc import Sequence

import pandas as pd


def gate_images(manifest: pd.DataFrame, classes: Sequence[str], per_class: int) -> list[str]:
    """Test images to judge on: for each class, its ``per_class`` test images with the lowest
    sha256 (stable as data is added), plus as many unknown-object test images; sorted."""
    test = manifest[manifest["split"] == "test"]
    chosen: set[str] = set()
    for name in classes:
        rows = test[(test["role"] == "known") & (test["class_name"] == name)]
        chosen.update(rows.sort_values("sha256").drop_duplicates("image")["image"].head(per_class))
    unknown = test[test["role"] == "unknown"].sort_values("sha256").drop_duplicates("image")
    chosen.update(unknown["image"].head(per_class))
    return sorted(chosen)


def unknown_gate_images(manifest: pd.DataFrame, max_images: int) -> list[str]:
    """Up to ``max_images`` images showing only unknown objects (role ``unknown``, any split:
    the seed's are trained on as background), lowest sha256 first; sorted."""
    if max_images <= 0:
        return []
    has_known = set(manifest.loc[manifest["role"] == "known", "image"])
    rows = manifest[(manifest["role"] == "unknown") & ~manifest["image"].isin(has_known)]
    return sorted(rows.sort_values("sha256").drop_duplicates("image")["image"].head(max_images))


def registration_gate_images(manifest: pd.DataFrame, classes: Sequence[str], max_images: int,
                             unknown_images: int = 0) -> list[str]:
    """:func:`gate_images` with ``max_images`` (``learn.old_eval_max_images``) shared out over
    the classes, but at least one each: with more classes than ``max_images`` every class is
    still judged; plus ``unknown_images`` (``learn.unknown_eval_max_images``) of
    :func:`unknown_gate_images`. The one rule that base training (priming the cache) and
    registrations use."""
    chosen = set(gate_images(manifest, classes, max(1, max_images // max(len(classes), 1))))
    return sorted(chosen | set(unknown_gate_images(manifest, unknown_images)))


def sheet_images(manifest: pd.DataFrame, images: Sequence[str], new_classes: Sequence[str],
                 new_n: int = 8, old_n: int = 4) -> list[str]:
    """The gate images a registration's detections sheet shows: up to ``new_n`` of the new
    classes' held-out views, then up to ``old_n`` of the others, in gate order."""
    new = set(manifest.loc[manifest["class_name"].isin(new_classes), "image"])
    return ([i for i in images if i in new][:new_n] + [i for i in images if i not in new][:old_n])


