"""Prefect task: evaluate a checkpoint on a split; the tables go to MLflow and to Prefect."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
from prefect import task
from prefect.artifacts import create_table_artifact
from prefect.cache_policies import NO_CACHE

from ml.config import EvaluateParams
from ml.detector.checkpoint import load_checkpoint
from ml.evaluation import evaluate
from ml.tracking import connect


def _metric_name(text: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "._-/" else "_" for ch in text)


@task(name="evaluate-detector", cache_policy=NO_CACHE, log_prints=False)  # pycocotools prints
def evaluate_checkpoint(
    checkpoint: Path,
    manifest: pd.DataFrame,
    data_root: Path,
    params: EvaluateParams,
    tracking_uri: str,
    run_id: str,
    split: str = "test",
    artifact_key: str = "evaluation",
) -> dict[str, Any]:
    """Per-class AP50/AP50:95/precision/recall + summary, logged as ``<split>/...`` metrics."""
    model = load_checkpoint(checkpoint)
    report = evaluate(model, manifest, data_root, params, split=split)
    client = connect(tracking_uri)
    metrics = {f"{split}/{k}": float(v) for k, v in report.summary.items()}
    for row in report.per_class.to_dict("records"):
        for key in ("ap50", "ap50_95", "precision", "recall"):
            metrics[f"{split}/{key}/{_metric_name(str(row['class']))}"] = float(row[key])
    for name, value in metrics.items():
        client.log_metric(run_id, name, value)
    client.log_table(run_id, data=report.per_class, artifact_file=f"eval/{split}_per_class.json")
    client.log_table(run_id, data=report.confusion.reset_index(),
                     artifact_file=f"eval/{split}_confusion.json")
    table = report.per_class.round(4).to_dict("records")
    create_table_artifact(key=artifact_key, table=table,
                          description=f"Per-class results on the {split} split")
    return {"summary": report.summary, "per_class": table,
            "confusion": report.confusion.to_string()}
