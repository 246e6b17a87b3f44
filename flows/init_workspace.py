"""``objreg init``: make a folder a workspace, creating only what is missing."""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from ml.redact import redact
from ml.workspace import Workspace
from tasks.versioning import init_data
from tasks.workspace import ensure_tracking_store, seed_dataset


@flow(name="init-workspace", log_prints=True)
def init_workspace(root: str, seed: bool = True) -> str:
    """git + DVC + remote, the MLflow store, and (unless ``seed`` is False: a cell with real
    data to import) the simulated seed dataset; returns a summary."""
    ws = Workspace(Path(root))
    params = ws.load_params()
    version = init_data(ws, params.workspace)
    uri = ensure_tracking_store(ws.mlflow_tracking_uri(params))
    seeded = seed_dataset(ws, params) if seed else None
    version = seeded or version
    lines = [
        f"workspace   {ws.root}",
        f"data        {version}{' (seed dataset generated)' if seeded else ''}"
        f"{'' if seed else ' (no seed: objreg data import adds labelled images)'}",
        # printed and logged (log_prints): no URL password or token in it
        f"mlflow      {redact(uri)}",
        f"dvc remote  {redact(ws.dvc_remote_url(params))}",
    ]
    return "\n".join(lines)
