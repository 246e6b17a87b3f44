"""Pick a labeler by name (``LabelParams.labeler`` or an explicit override)."""

from __future__ import annotations

from pathlib import Path

from ml.config import LabelParams
from ml.labeling.background import BackgroundLabeler
from ml.labeling.base import BaseLabeler
from ml.labeling.classical import ClassicalLabeler

LABELERS: tuple[str, ...] = ("classical", "background", "learned")


def make_labeler(
    params: LabelParams | None = None,
    name: str | None = None,
    checkpoint: str | Path | None = None,
) -> BaseLabeler:
    """The labeler ``name`` (default ``params.labeler``). ``checkpoint``: the learned labeler's
    weights (default ``params.learned_checkpoint``)."""
    params = params or LabelParams()
    name = name or params.labeler
    if name == "classical":
        return ClassicalLabeler(params)
    if name == "background":
        return BackgroundLabeler(params)
    if name == "learned":
        from ml.labeling.learned import LearnedLabeler  # torch only when needed

        return LearnedLabeler(params, checkpoint=checkpoint)
    raise ValueError(f"unknown labeler {name!r}; choose from {', '.join(LABELERS)}")
