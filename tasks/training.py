"""Prefect task: train a detector under its time budget (all logic in ``ml.engine``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
from prefect import task
from prefect.cache_policies import NO_CACHE

from ml.config import LossParams, ModelParams, TrainParams
from ml.detector.model import build_detector
from ml.engine.runner import train_detector
from ml.tracking import connect


@task(name="train-detector", cache_policy=NO_CACHE, log_prints=False)  # pycocotools prints
def train_base_detector(
    classes: list[str],
    manifest: pd.DataFrame,
    data_root: Path,
    model_params: ModelParams,
    train_params: TrainParams,
    out_dir: Path,
    tracking_uri: str,
    run_id: str,
    checkpoint_extra: dict[str, Any],
    resume: bool = False,
    loss: LossParams | None = None,
) -> dict[str, Any]:
    """Build a fresh detector for ``classes`` (classifier loss ``loss``; None: standard) and
    train it; a JSON-able summary of the run."""
    hooks = []
    if loss is None or loss.kind == "standard":
        model = build_detector(classes, model_params)
    else:
        from ml.openset.heads import build_open_set_detector, open_set_hooks

        model = build_open_set_detector(classes, model_params, loss)
        hooks = open_set_hooks(model)
    result = train_detector(
        model, manifest, data_root, train_params, out_dir=out_dir,
        mlflow_client=connect(tracking_uri), run_id=run_id,
        checkpoint_extra=checkpoint_extra,
        resume_from=out_dir if resume and (out_dir / "last.pt").is_file() else None,
        hooks=hooks,
    )
    best = result.best_checkpoint_path or result.checkpoint_path
    return {
        "checkpoint": str(best),
        "steps": result.steps,
        "epochs": round(result.epochs, 2),
        "seconds": round(result.seconds, 1),
        "stop_reason": result.stop_reason,
        "images_per_s": round(result.images_per_s, 2),
        "final_losses": result.final_losses,
    }
