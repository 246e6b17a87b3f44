"""Prefect task: train a detector under its time budget (all logic in ``ml.engine``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
from prefect import task
from prefect.cache_policies import NO_CACHE

from ml.config import LossParams, ModelParams, TrainParams
from ml.engine.runner import train_detector
from ml.openset.heads import detector_for_loss
from ml.tracking import connect


@task(name="train-detector", cache_policy=NO_CACHE, log_prints=False)  # pycocotools prints
def train_base_detector(classes: list[str], manifest: pd.DataFrame, data_root: Path,
                        model_params: ModelParams, train_params: TrainParams, out_dir: Path,
                        tracking_uri: str, run_id: str, checkpoint_extra: dict[str, Any],
                        resume: bool = False, loss: LossParams | None = None) -> dict[str, Any]:
    """A fresh detector for ``classes`` (classifier loss ``loss``; None: standard), trained;
    :meth:`ml.engine.runner.TrainResult.summary`."""
    model, hooks = detector_for_loss(classes, model_params, loss)
    resume_from = out_dir if resume and (out_dir / "last.pt").is_file() else None
    return train_detector(model, manifest, data_root, train_params, out_dir=out_dir,
                          mlflow_client=connect(tracking_uri), run_id=run_id, hooks=hooks,
                          checkpoint_extra=checkpoint_extra, resume_from=resume_from).summary()
