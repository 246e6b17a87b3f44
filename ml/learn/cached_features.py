"""Which pictures of a registration run from cached body maps (see :mod:`ml.detector.feature_cache`).

Only while the body is frozen (``learn.freeze`` is ``backbone`` or ``backbone_fpn``: its
weights and BatchNorm statistics stay as the champion had them); with ``freeze = none`` the
body trains and every picture runs through it.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import pandas as pd
from torch import nn

from ml.config import LearnParams
from ml.detector.feature_cache import FeatureSource, FeatureStore
from ml.detector.features import supports_features


def caches_body_maps(learn: LearnParams) -> bool:
    """Whether ``learn`` keeps the frozen body's maps (the feature cache on, the body frozen)."""
    return learn.feature_cache != "off" and learn.freeze != "none"


def feature_store(model: nn.Module, learn: LearnParams, folder: Path | None) -> FeatureStore | None:
    """The store of ``model``'s body maps in ``folder``, or None when ``learn`` caches none
    (``feature_cache`` off, the body trains, no folder, or a backbone without an FPN split)."""
    if not caches_body_maps(learn) or folder is None:
        return None
    if not supports_features(model):
        return None
    return FeatureStore(model, folder, learn.feature_cache_mb)


def sha_of(manifest: pd.DataFrame, images: Sequence[str] | None = None) -> dict[str, str]:
    """Image path -> sha256, for ``images`` (default: all of the manifest's)."""
    rows = manifest if images is None else manifest[manifest["image"].isin(set(images))]
    rows = rows.drop_duplicates("image")
    return dict(zip(rows["image"], rows["sha256"], strict=True))


def training_source(store: FeatureStore | None, frame: pd.DataFrame, added: Sequence[str],
                    learn: LearnParams, hflip: float) -> FeatureSource | None:
    """The training pictures served from ``store``: the train split's old-class, unknown and
    background pictures, and with ``feature_cache = all`` the new views too."""
    if store is None:
        return None
    rows = frame[frame["split"] == "train"]
    if learn.feature_cache == "old":
        new_views = set(rows.loc[rows["class_name"].isin(set(added)), "image"])
        rows = rows[~rows["image"].isin(new_views)]
    return FeatureSource(store, sha_of(rows), hflip)
