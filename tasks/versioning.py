"""Prefect tasks over the dataset registry (:mod:`ml.dataset.versioning`).

Thin wrappers: all logic lives in ``ml/``. Every task has side effects on (or reads the live
state of) the workspace, so none is ever cached (``NO_CACHE``) and none retries by itself; the
registry's own file lock serialises concurrent data changes.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import task
from prefect.cache_policies import NO_CACHE

from ml.config import WorkspaceParams
from ml.dataset.change import DataChange, check_data_dir
from ml.dataset.exporters import export_coco
from ml.dataset.importers import import_dataset
from ml.dataset.versioning import DataRepo, Recovery, Stage
from ml.workspace import Workspace


@task(name="data-init", cache_policy=NO_CACHE)
def init_data(ws: Workspace, params: WorkspaceParams) -> str:
    """git + DVC + remote + data/ layout; returns the current data version."""
    return DataRepo(ws, params).init()


@task(name="data-recover", cache_policy=NO_CACHE)
def recover_data(ws: Workspace, params: WorkspaceParams) -> Recovery | None:
    """Settle a change a killed process left half done (see ``DataRepo.recover``)."""
    return DataRepo(ws, params).recover()


@task(name="data-commit", cache_policy=NO_CACHE)
def commit_data(ws: Workspace, params: WorkspaceParams, reason: str,
                change: DataChange | Stage) -> str:
    """The one way data/ changes; returns the new data version."""
    return DataRepo(ws, params).commit_change(reason, change)


@task(name="data-import", cache_policy=NO_CACHE)
def import_data(ws: Workspace, params: WorkspaceParams, fmt: str, source: Path, session: str,
                options: dict[str, Any] | None = None) -> dict[str, Any]:
    """Import a labelled dataset as one new data version: version, images, rows, skipped."""
    result = import_dataset(fmt, Path(source), session, **(options or {}))
    version = DataRepo(ws, params).commit_change(f"import {fmt} {session}", result.change())
    return {"version": version, "images": result.n_images, "rows": len(result.rows),
            "skipped": result.skipped}


@task(name="data-checkout", cache_policy=NO_CACHE)
def checkout_data(ws: Workspace, params: WorkspaceParams, version: str) -> str:
    """Restore an older data version (committed as "data: checkout <version>")."""
    return DataRepo(ws, params).checkout(version)


@task(name="data-export-coco", cache_policy=NO_CACHE)
def export_data_coco(ws: Workspace, params: WorkspaceParams, out: Path,
                     split: str | None = None) -> dict[str, int]:
    """Write the current manifest as COCO JSON; returns image/annotation counts."""
    repo = DataRepo(ws, params)
    check_data_dir(ws.data_dir)
    coco = export_coco(repo.manifest(), repo.classes(), Path(out), split)
    return {"images": len(coco["images"]), "annotations": len(coco["annotations"])}
