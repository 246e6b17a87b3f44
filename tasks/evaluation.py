"""Prefect task: evaluate a checkpoint on a split; the tables go to MLflow and to Prefect."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
from prefect import task
from prefect.artifacts import create_markdown_artifact, create_table_artifact
from prefect.cache_policies import NO_CACHE

from ml.config import EvaluateParams, TrainParams
from ml.detector.checkpoint import load_checkpoint, save_checkpoint
from ml.engine.runner import training_scenes
from ml.evaluation import detections_sheet, evaluate, sheet_test_images
from ml.openset.rejection import fit_unknown_rejection, predict_reporting_unknowns
from ml.progress import progress_bar
from ml.tracking import connect, log_evaluation
from tasks.artifacts import detections_markdown


@task(name="evaluate-detector", cache_policy=NO_CACHE, log_prints=False)  # pycocotools prints
def evaluate_checkpoint(checkpoint: Path, manifest: pd.DataFrame, data_root: Path, params: EvaluateParams,
                        tracking_uri: str, run_id: str, split: str = "test",
                        artifact_key: str = "evaluation") -> dict[str, Any]:
    """Per-class AP50/AP50:95/precision/recall + summary, logged as ``<split>/...`` metrics."""
    with progress_bar(f"evaluate ({split})") as progress:
        report = evaluate(load_checkpoint(checkpoint), manifest, data_root, params, split=split,
                          progress=progress)
    log_evaluation(connect(tracking_uri), run_id, split, report.summary, report.per_class, report.confusion)
    table = report.per_class.round(4).to_dict("records")
    create_table_artifact(key=artifact_key, table=table,
                          description=f"Per-class results on the {split} split")
    return {"summary": report.summary, "per_class": table, "confusion": report.confusion.to_string()}


@task(name="fit-unknown-rejection", cache_policy=NO_CACHE)
def fit_unknown_rule(checkpoint: Path, manifest: pd.DataFrame, data_root: Path,
                     params: EvaluateParams, train: TrainParams | None = None) -> dict[str, Any] | None:
    """Fit the unknown-object rule on training images (composed into scenes as ``train``'s
    were, when it composed any) and keep it in ``checkpoint``'s sidecar."""
    model = load_checkpoint(checkpoint)
    scenes = training_scenes(manifest, model.classes, data_root, train) if train else None
    rule = fit_unknown_rejection(model, manifest, data_root, params, group_transforms=scenes)
    if rule is not None:
        model.unknown_rejection = rule
        save_checkpoint(model, checkpoint, (model.checkpoint_meta or {}).get("extra"))
    return rule


@task(name="detections-sheet", cache_policy=NO_CACHE)
def save_detections(
    images: list[Path],
    predictions: list[dict[str, Any]],
    classes: list[str],
    out_path: Path,
    score_threshold: float,
    tracking_uri: str | None = None,
    run_id: str | None = None,
) -> Path:
    """Draw the detections sheet (:func:`ml.evaluation.detections_sheet`) and log it to the
    MLflow run under ``eval/``; the Prefect artifact is :func:`detections_markdown`'s."""
    sheet = detections_sheet(images, predictions, classes, out_path, score_threshold)
    if tracking_uri is not None and run_id is not None:
        connect(tracking_uri).log_artifact(run_id, str(sheet), artifact_path="eval")
    return sheet


TEST_SHEET_TITLE = "base model on test images"


@task(name="test-detections-sheet", cache_policy=NO_CACHE)
def publish_test_detections(checkpoint: Path, manifest: pd.DataFrame, data_root: Path,
                            params: EvaluateParams, out_path: Path, tracking_uri: str, run_id: str,
                            n_images: int = 8) -> Path | None:
    """The detections sheet of ``checkpoint`` on :func:`ml.evaluation.sheet_test_images`; None
    when the test split has no known-object images."""
    paths = [data_root / i for i in sheet_test_images(manifest, n_images)]
    if not paths:
        return None
    model = load_checkpoint(checkpoint)
    predictions = predict_reporting_unknowns(model, paths, params.score_threshold)
    sheet = save_detections.fn(paths, predictions, model.classes, out_path, params.score_threshold,
                               tracking_uri, run_id)
    markdown = detections_markdown(sheet, TEST_SHEET_TITLE, len(paths), params.score_threshold)
    create_markdown_artifact(markdown, key="base-detections", description=TEST_SHEET_TITLE)
    return sheet
