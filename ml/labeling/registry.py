"""The learned labeler in the MLflow registry, as its own model (``objreg-labeler``)."""

from __future__ import annotations

from pathlib import Path

from mlflow import MlflowClient

from ml.detector.checkpoint import load_checkpoint
from ml.registry import register_and_alias
from ml.tracking import CHAMPION, RegisteredModel

LABELER_MODEL_NAME = "objreg-labeler"


def register_labeler(
    client: MlflowClient,
    run_id: str,
    checkpoint: str | Path,
    model_name: str = LABELER_MODEL_NAME,
    tags: dict[str, str] | None = None,
    alias: str | None = CHAMPION,
) -> RegisteredModel:
    """Register the labeler checkpoint (a weights file with its sidecar) as a new version of
    ``model_name`` under run ``run_id``, and point ``alias`` at it (None: no alias).

    The checkpoint is loaded first (hash-checked; a one-class "object" detector is required)
    and saved again as ``model.pt`` + ``model.json``, the layout every registered model has.
    """
    model = load_checkpoint(checkpoint)
    if len(model.classes) != 1:
        raise ValueError(
            f"{checkpoint}: a labeler has one class ('object'), this one has {model.classes}"
        )
    tags = {"role": "labeler", **{k: str(v) for k, v in (tags or {}).items()}}
    return register_and_alias(client, run_id, model, model_name, tags, alias)
