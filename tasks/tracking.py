"""Prefect tasks for MLflow runs: open one (tagged with data version and git revision), close it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import pandas as pd
from prefect import get_run_logger, task
from prefect.cache_policies import NO_CACHE
from prefect.runtime import flow_run

from ml.config import Params
from ml.engine.hooks import log_learning_curve as draw
from ml.tracking import cell_tags, connect, create_run, manifest_dataset
from ml.workspace import Workspace, git_revision


@task(name="mlflow-start-run", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=[2, 5])
def start_run(ws: Workspace, params: Params, experiment: str, run_name: str, tags: dict[str, str],
              manifest: pd.DataFrame | None = None, data_version: str = "") -> str:
    """Create a run in the workspace's store; tags it with the data version, git revision, Prefect
    flow run id and cell, and logs the manifest as the run's training dataset (digest = the data
    version)."""
    dataset = manifest_dataset(manifest, ws.data_dvc, data_version) if manifest is not None \
        and data_version else None
    lineage = {"data.version": data_version, "git.commit": git_revision(ws.root),
               "prefect.flow_run_id": str(flow_run.get_id() or ""), **cell_tags(params.workspace.cell)}
    return create_run(connect(ws.mlflow_tracking_uri(params)), experiment, ws.mlflow_artifacts_dir(params),
                      run_name, {**lineage, **tags}, dataset)


@task(name="mlflow-end-run", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=[2, 5])
def end_run(tracking_uri: str, run_id: str, status: str = "FINISHED") -> None:
    connect(tracking_uri).set_terminated(run_id, status=status)


@contextmanager
def tracked_run(ws: Workspace, params: Params, *args: Any, **kwargs: Any) -> Iterator[str]:
    """:func:`start_run` with the same arguments; yield the run id, and end the run FINISHED, or
    FAILED when the block raises."""
    run_id = start_run(ws, params, *args, **kwargs)
    status = "FAILED"
    try:
        yield run_id
        status = "FINISHED"
    finally:
        end_run(ws.mlflow_tracking_uri(params), run_id, status)


@task(name="learning-curve", cache_policy=NO_CACHE)
def log_learning_curve(tracking_uri: str, run_id: str, curve: dict[str, Any]) -> None:
    """The learning curve of ``curve`` (a training's ``loss_history`` and ``evals``) drawn into
    the run (:func:`ml.engine.hooks.log_learning_curve`); a failure is logged, never raised: the
    model it illustrates is registered already."""
    try:
        draw(connect(tracking_uri), run_id, curve.get("loss_history") or [], curve.get("evals") or [])
    except Exception as err:  # noqa: BLE001 - a picture must not fail a registration
        get_run_logger().warning(f"the learning curve was not drawn: {err}")
