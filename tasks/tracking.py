"""Prefect tasks for MLflow runs: open one (tagged with data version and git revision), close it."""

from __future__ import annotations

import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pandas as pd
from prefect import task
from prefect.cache_policies import NO_CACHE
from prefect.runtime import flow_run

from ml.tracking import connect, ensure_experiment, log_dataset, manifest_dataset
from ml.workspace import Workspace


def git_revision(root: Path) -> str:
    """HEAD of the workspace repository ("" outside git)."""
    done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True)
    return done.stdout.strip() if done.returncode == 0 else ""


@task(name="mlflow-start-run", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=[2, 5])
def start_run(
    ws: Workspace,
    tracking_uri: str,
    artifacts_dir: Path,
    experiment: str,
    run_name: str,
    tags: dict[str, str],
    manifest: pd.DataFrame | None = None,
    data_version: str = "",
) -> str:
    """Create a run; tags it with the data version, git revision and Prefect flow run id, and
    logs the manifest as the run's training dataset (digest = the data version)."""
    client = connect(tracking_uri)
    experiment_id = ensure_experiment(client, experiment, artifacts_dir)
    all_tags = {
        "data.version": data_version,
        "git.commit": git_revision(ws.root),
        "prefect.flow_run_id": str(flow_run.get_id() or ""),
        "mlflow.runName": run_name,
        **tags,
    }
    run = client.create_run(experiment_id, run_name=run_name, tags=all_tags)
    if manifest is not None and data_version:
        dataset = manifest_dataset(manifest, ws.data_dvc, data_version)
        log_dataset(client, run.info.run_id, dataset, context="training")
    return run.info.run_id


@task(name="mlflow-end-run", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=[2, 5])
def end_run(tracking_uri: str, run_id: str, status: str = "FINISHED") -> None:
    connect(tracking_uri).set_terminated(run_id, status=status)


@contextmanager
def tracked_run(ws: Workspace, tracking_uri: str, *args: Any, **kwargs: Any) -> Iterator[str]:
    """:func:`start_run` with the same arguments; yield the run id, and end the run FINISHED, or
    FAILED when the block raises."""
    run_id = start_run(ws, tracking_uri, *args, **kwargs)
    status = "FAILED"
    try:
        yield run_id
        status = "FINISHED"
    finally:
        end_run(tracking_uri, run_id, status)
