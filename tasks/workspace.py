"""Prefect tasks that set a workspace up: the MLflow store and the seed dataset."""

from __future__ import annotations

import shutil

from prefect import task
from prefect.cache_policies import NO_CACHE

from ml.config import Params
from ml.dataset.versioning import DataRepo
from ml.progress import progress_bar
from ml.seed import seed_change
from ml.tracking import ensure_store
from ml.workspace import Workspace


@task(name="tracking-store", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=[2, 5])
def ensure_tracking_store(tracking_uri: str) -> str:
    """Create and migrate the MLflow store once, before any run writes to it."""
    ensure_store(tracking_uri)
    return tracking_uri


@task(name="seed-dataset", cache_policy=NO_CACHE)
def seed_dataset(ws: Workspace, params: Params) -> str | None:
    """Render and commit the seed dataset when data/ holds no images; the new version or None."""
    repo = DataRepo(ws, params.workspace)
    if len(repo.manifest()):
        return None
    staging = ws.staging_dir / "seed"
    with progress_bar("seed dataset") as progress:
        change = seed_change(staging, params.seed, params.sim, progress)
    try:
        return repo.commit_change("seed dataset", change)
    finally:
        shutil.rmtree(staging, ignore_errors=True)
