"""Prefect tasks for the open-set experiment (all logic in ``ml.openset``)."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path
from typing import Any

import matplotlib.pyplot as plt
import pandas as pd
from prefect import task
from prefect.cache_policies import NO_CACHE

from ml.config import EvaluateParams, LossParams, ModelParams, SimParams, TrainParams
from ml.evaluation import detections_sheet
from ml.openset.data import (
    ETH80_KNOWN,
    SIM_KNOWN,
    add_real_unknowns,
    build_eth80_open_set,
    build_sim_open_set,
)
from ml.openset.experiment import comparison_row, evaluate_open_set, load_model, train_with_loss
from ml.tracking import connect, log_params


@task(name="open-set-data", cache_policy=NO_CACHE)
def prepare_open_set_data(data: str, out_dir: Path, sim: SimParams, seed: int,
                          eth80_root: Path | None, train_instances: int = 60,
                          test_instances: int = 30,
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
    """Test metrics (+ with magnitude rejection) and the t-SNE figure, logged to ``run_id``."""
    model = load_model(training["checkpoint"])
    ev = evaluate_open_set(model, manifest, data_root, params, title=title, seed=seed)
    client = connect(tracking_uri)
    for key, value in ev.report.summary.items():
        client.log_metric(run_id, f"test/{key}", float(value))
    for key, value in ev.rejected.summary.items():
        client.log_metric(run_id, f"test_rejected/{key}", float(value))
    client.log_metric(run_id, "rejection/threshold", ev.threshold)
    client.log_table(run_id, data=ev.report.per_class, artifact_file="eval/test_per_class.json")
    client.log_table(run_id, data=ev.report.confusion.reset_index(), artifact_file="eval/test_confusion.json")
    client.log_figure(run_id, ev.figure, "tsne.png")
    with tempfile.TemporaryDirectory() as tmp:
        sheet = detections_sheet(ev.sheet_images, ev.sheet_predictions, list(model.classes),
                                 Path(tmp) / "detections.jpg", params.score_threshold)
        client.log_artifact(run_id, str(sheet), artifact_path="eval")
        if figure_path is not None:
            figure_path.parent.mkdir(parents=True, exist_ok=True)
            ev.figure.savefig(figure_path, dpi=110)
            shutil.copyfile(sheet, figure_path.with_name(figure_path.stem.replace("tsne_", "detections_")
                                                         + ".jpg"))
    plt.close(ev.figure)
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
