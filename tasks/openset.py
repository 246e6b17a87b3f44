"""Prefect tasks for the open-set experiment (all logic in ``ml.openset``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
from prefect import task
from prefect.cache_policies import NO_CACHE

from ml.config import EvaluateParams, LossParams, ModelParams, SimParams, TrainParams
from ml.openset.data import open_set_data
from ml.openset.experiment import (
    comparison_row,
    evaluate_open_set,
    load_model,
    log_open_set_evaluation,
    train_with_loss,
)
from ml.tracking import connect, log_params


@task(name="open-set-data", cache_policy=NO_CACHE)
def prepare_open_set_data(data: str, out_dir: Path, sim: SimParams, seed: int,
                          eth80_root: Path | None, train_instances: int = 60,
                          test_instances: int = 30, real_unknowns: Path | None = None,
                          background_photos: int = 0) -> tuple[pd.DataFrame, Path]:
    """:func:`ml.openset.data.open_set_data`: ``(manifest, data_root)`` of the experiment."""
    return open_set_data(data, out_dir, sim, seed, eth80_root, train_instances, test_instances,
                         real_unknowns, background_photos)


@task(name="open-set-train", cache_policy=NO_CACHE)
def train_open_set_model(classes: list[str], manifest: pd.DataFrame, data_root: Path,
                         model: ModelParams, train: TrainParams, loss: LossParams, out_dir: Path,
                         tracking_uri: str, run_id: str) -> dict[str, Any]:
    """Train one model with ``loss``; a JSON-able summary with its checkpoint."""
    client = connect(tracking_uri)
    _, result = train_with_loss(
        classes, manifest, data_root, model, train, loss, out_dir, mlflow_client=client, run_id=run_id,
        log_params={"model": model.model_dump(), "train": train.model_dump(), "loss": loss.model_dump()},
        progress=False,
    )
    return {"checkpoint": str(result.checkpoint_path), "steps": result.steps,
            "epochs": round(result.epochs, 2), "seconds": round(result.seconds, 1),
            "stop_reason": result.stop_reason, "final_losses": result.final_losses}


@task(name="open-set-evaluate", cache_policy=NO_CACHE)
def evaluate_open_set_model(loss: str, training: dict[str, Any], manifest: pd.DataFrame,
                            data_root: Path, params: EvaluateParams, tracking_uri: str, run_id: str,
                            title: str, figure_path: Path | None, seed: int) -> dict[str, Any]:
    """Test metrics (+ with magnitude rejection) and the t-SNE figure, logged to ``run_id``
    (:func:`ml.openset.experiment.log_open_set_evaluation`); the comparison's row."""
    model = load_model(training["checkpoint"])
    ev = evaluate_open_set(model, manifest, data_root, params, title=title, seed=seed)
    log_open_set_evaluation(connect(tracking_uri), run_id, ev, list(model.classes),
                            params.score_threshold, figure_path)
    return comparison_row(loss, training, ev.report.summary, ev.rejected.summary, ev.threshold,
                          ev.by_set, ev.sweep)


@task(name="open-set-log-comparison", cache_policy=NO_CACHE)
def log_comparison(tracking_uri: str, run_id: str, rows: list[dict[str, Any]], markdown: str,
                   params: dict[str, Any]) -> None:
    client = connect(tracking_uri)
    log_params(client, run_id, params)
    client.log_table(run_id, data=pd.DataFrame([{k: v for k, v in r.items() if k not in ("by_set", "sweep")}
                                                for r in rows]), artifact_file="comparison.json")
    by_set = [{"loss": r["loss"], "unknown_set": name, **counts}
              for r in rows for name, counts in r.get("by_set", {}).items()]
    if by_set:
        client.log_table(run_id, data=pd.DataFrame(by_set), artifact_file="comparison_by_unknown_set.json")
    client.log_text(run_id, markdown, "comparison.md")
