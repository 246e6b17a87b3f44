"""Prefect tasks over automatic labelling (:mod:`ml.labeling`). Thin wrappers: the logic lives
in ``ml/``. All have side effects (files, MLflow, artifacts) or read files that change, so none
is cached (``NO_CACHE``)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
from prefect import task
from prefect.artifacts import create_markdown_artifact
from prefect.cache_policies import NO_CACHE

from ml.config import LabelParams, TrainParams
from ml.labeling import SEVERAL_OBJECTS, LabelResult, contact_sheet, make_labeler, split_flagged
from ml.tracking import connect
from tasks.artifacts import image_markdown


@task(name="label-images", cache_policy=NO_CACHE)
def label_images(
    images: list[Path],
    reference: Path | None,
    params: LabelParams,
    labeler: str | None = None,
    checkpoint: Path | None = None,
) -> list[LabelResult]:
    """Label ``images`` (one object each) with ``labeler`` (default ``params.labeler``)."""
    return make_labeler(params, labeler, checkpoint).label(images, reference)


@task(name="resolve-mixed-views", cache_policy=NO_CACHE)
def resolve_mixed_views(results: list[LabelResult], champion_path: Path | None,
                        params: LabelParams) -> tuple[list[LabelResult], int]:
    """The views flagged ``several_objects`` resolved with the champion at ``champion_path``
    (:func:`ml.labeling.mixed.resolve_with_champion`); none without a champion."""
    if champion_path is None or not any(SEVERAL_OBJECTS in r.flags for r in results):
        return list(results), 0
    # torch and the evaluation code (~7 s to import): only for a mixed capture
    from ml.detector.checkpoint import load_checkpoint
    from ml.labeling.mixed import resolve_with_champion

    return resolve_with_champion(results, load_checkpoint(champion_path), params)


def sheet_markdown(results: list[LabelResult], sheet: Path, title: str) -> str:
    """Markdown for the artifact: counts, the flagged images as a table, the sheet inline."""
    accepted, flagged = split_flagged(results)
    lines = [f"# {title}", "", f"{len(accepted)} accepted, {len(flagged)} flagged "
             f"(left out of training unless accepted). Sheet: `{sheet}`", ""]
    if flagged:
        lines += ["| image | flags | confidence |", "| --- | --- | --- |"]
        lines += [f"| {r.image.name} | {r.flags_text} | {r.confidence:.2f} |" for r in flagged]
        lines.append("")
    picture = image_markdown(sheet, "contact sheet")
    if picture:
        lines.append(picture)
    return "\n".join(lines)


@task(name="label-contact-sheet", cache_policy=NO_CACHE)
def publish_contact_sheet(results: list[LabelResult], out_path: Path, title: str = "labels",
                          artifact_key: str | None = "label-contact-sheet",
                          tracking_uri: str | None = None, run_id: str | None = None) -> Path:
    """Draw the contact sheet, show it as a Prefect markdown artifact (``artifact_key``; None:
    none) and log it to the MLflow run (``tracking_uri`` + ``run_id``) under ``labels/``."""
    sheet = contact_sheet(results, out_path, title=title)
    if artifact_key is not None:
        create_markdown_artifact(sheet_markdown(results, sheet, title), key=artifact_key,
                                 description=f"automatic labels: {title}")
    if tracking_uri is not None and run_id is not None:
        connect(tracking_uri).log_artifact(run_id, str(sheet), artifact_path="labels")
    return sheet


@task(name="train-labeler", cache_policy=NO_CACHE)
def train_labeler(base_checkpoint: Path, manifest: pd.DataFrame, data_root: Path,
                  train_params: TrainParams, out_dir: Path, label_params: LabelParams,
                  tracking_uri: str | None = None, run_id: str | None = None,
                  extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """Train the class-agnostic labeler on the base data (``label.learned_init``: a fresh one
    of the base checkpoint's architecture, or from its weights)."""
    from ml.labeling.learned import train_learned_labeler

    client = connect(tracking_uri) if tracking_uri is not None and run_id is not None else None
    return train_learned_labeler(base_checkpoint, manifest, data_root, train_params, out_dir,
                                 init=label_params.learned_init,
                                 trainable=label_params.learned_trainable, mlflow_client=client,
                                 run_id=run_id if client is not None else None, extra=extra).summary()


@task(name="register-labeler", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=[2, 5])
def register_labeler(tracking_uri: str, run_id: str, checkpoint: Path, model_name: str,
                     tags: dict[str, str]) -> dict[str, str]:
    """Register the labeler checkpoint as a new ``model_name`` version, alias ``champion``."""
    from ml.labeling.registry import register_labeler as register

    version = register(connect(tracking_uri), run_id, checkpoint, model_name, tags)
    return {"model": model_name, "version": version.version, "alias": "champion"}
