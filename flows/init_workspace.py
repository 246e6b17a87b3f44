"""``objreg init``: make a folder a workspace, creating only what is missing."""

from __future__ import annotations

from pathlib import Path

import yaml
from prefect import flow

from ml.config import Params
from ml.workspace import PARAMS_FILE, Workspace, WorkspaceError, find_workspace
from tasks.versioning import init_data
from tasks.workspace import ensure_tracking_store, seed_dataset

PARAMS_HEADER = "# objreg parameters: one section per flow/stage. See README.md, section Parameters.\n"


def prepare_folder(path: Path | None) -> Path:
    """The workspace root for ``init``/``demo``: ``path``, else the current workspace, else cwd.

    A folder without ``params.yaml`` gets one holding the defaults.
    """
    if path is None:
        try:
            return find_workspace().root
        except WorkspaceError:
            path = Path.cwd()
    root = Path(path).expanduser().resolve()
    if root.exists() and not root.is_dir():
        raise NotADirectoryError(f"{root}: not a folder")
    root.mkdir(parents=True, exist_ok=True)
    params_file = root / PARAMS_FILE
    if not params_file.exists():
        text = yaml.safe_dump(Params().model_dump(), sort_keys=False)
        params_file.write_text(PARAMS_HEADER + text, encoding="utf-8")
    return root


@flow(name="init-workspace", log_prints=True)
def init_workspace(root: str) -> str:
    """git + DVC + remote, the MLflow store, and the seed dataset; returns a summary."""
    ws = Workspace(Path(root))
    params = ws.load_params()
    version = init_data(ws, params.workspace)
    uri = ensure_tracking_store(ws.mlflow_tracking_uri(params))
    seeded = seed_dataset(ws, params)
    version = seeded or version
    lines = [
        f"workspace   {ws.root}",
        f"data        {version}{' (seed dataset generated)' if seeded else ''}",
        f"mlflow      {uri}",
        f"dvc remote  {ws.dvc_remote_url(params)}",
    ]
    return "\n".join(lines)
