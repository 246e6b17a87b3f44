"""Prefect tasks for MLflow runs: open one (tagged with data version and git revision), close it."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pandas as pd
from prefect import task
from prefect.cache_policies import NO_CACHE
from prefect.runtime import flow_run

from ml.tracking import connect, create_run, manifest_dataset
from ml.workspace import Workspace, git_revision


@task(name="mlflow-start-run", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=[2, 5])
def start_run(ws: Workspace, tracking_uri: str, artifacts_dir: Path, experiment: str, run_name: str,
              tags: dict[str, str], manifest: pd.DataFrame | None = None, data_version: str = "") -> str:
    """Create a run; tags it with the data version, git revision and Prefect flow run id, and
    logs the manifest as the run's training dataset (digest = the data version)."""
    dataset = manifest_dataset(manifest, ws.data_dvc, data_version) if manifest is not None \
        and data_version else None
    lineage = {"data.version": data_version, "git.commit": git_revision(ws.root),
               "prefect.flow_run_id": str(flow_run.get_id() or "")}
    return create_run(connect(tracking_uri), experiment, artifacts_dir, run_name,
                      {**lineage, **tags}, dataset)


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
