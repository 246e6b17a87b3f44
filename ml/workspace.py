"""The workspace: the folder that holds ``params.yaml`` and all of objreg's state.

Layout (relative to the workspace root)::

    params.yaml          every knob (ml.config)
    data/                the dataset, tracked by DVC through data.dvc
    data.dvc             the data version (its md5 is the data version id)
    mlflow.db            MLflow tracking + registry store (sqlite)
    mlartifacts/         MLflow artifacts
    .prefect/            Prefect's home (ephemeral server DB, results)
    .dvc/                DVC config and cache
    .dvc-remote/         the default DVC remote (a folder)
    .objreg/             locks, journals, quarantine, staging, run scratch

The workspace is found from ``--workspace``, else ``OBJREG_WORKSPACE``, else the nearest folder
upwards from the current directory that holds ``params.yaml``.
"""

from __future__ import annotations

import os
import subprocess
from dataclasses import dataclass
from pathlib import Path

from ml.config import Params, load_params

WORKSPACE_ENV = "OBJREG_WORKSPACE"
PARAMS_FILE = "params.yaml"


class WorkspaceError(RuntimeError):
    """No workspace could be found, or it is not usable."""


@dataclass(frozen=True)
class Workspace:
    """Paths of one workspace. Cheap to build; touches nothing on disk."""

    root: Path

    @property
    def params_file(self) -> Path:
        return self.root / PARAMS_FILE

    @property
    def data_dir(self) -> Path:
        return self.root / "data"

    @property
    def data_dvc(self) -> Path:
        return self.root / "data.dvc"

    @property
    def state_dir(self) -> Path:
        return self.root / ".objreg"

    @property
    def quarantine_dir(self) -> Path:
        return self.state_dir / "quarantine"

    @property
    def staging_dir(self) -> Path:
        return self.state_dir / "staging"

    @property
    def runs_dir(self) -> Path:
        return self.state_dir / "runs"

    @property
    def worker_file(self) -> Path:
        """The warm registration worker's record (``objreg worker``), while one runs."""
        return self.state_dir / "worker.json"

    @property
    def lock_file(self) -> Path:
        return self.state_dir / "data.lock"

    @property
    def replay_memory_file(self) -> Path:
        """The old classes' replayed images (:class:`ml.learn.replay.ReplayMemory`)."""
        return self.state_dir / "replay-memory.json"

    @property
    def prediction_cache_dir(self) -> Path:
        """Registered versions' detections on the gate images; safe to delete."""
        return self.state_dir / "cache" / "predictions"

    @property
    def feature_cache_dir(self) -> Path:
        """The frozen body's maps (``learn.feature_cache``); safe to delete."""
        return self.state_dir / "cache" / "features"

    def load_params(self) -> Params:
        return load_params(self.params_file)

    def resolve(self, path: str | Path) -> Path:
        """A path from params: absolute stays, relative is taken from the workspace root."""
        path = Path(path).expanduser()
        return path if path.is_absolute() else self.root / path

    def mlflow_tracking_uri(self, params: Params) -> str:
        """``MLFLOW_TRACKING_URI`` wins, then params, then the workspace's sqlite file."""
        uri = os.environ.get("MLFLOW_TRACKING_URI") or params.workspace.mlflow_tracking_uri
        return uri or f"sqlite:///{self.root / 'mlflow.db'}"

    def mlflow_artifacts_dir(self, params: Params) -> Path:
        return self.resolve(params.workspace.mlflow_artifacts)

    def prefect_home(self, params: Params) -> Path:
        return self.resolve(params.workspace.prefect_home)

    def dvc_remote_url(self, params: Params) -> str:
        """A URL (s3://, ssh://, ...) is kept as is; a folder is made absolute."""
        remote = params.workspace.dvc_remote
        return remote if "://" in remote else str(self.resolve(remote))


def find_workspace(explicit: str | Path | None = None, start: Path | None = None) -> Workspace:
    """The workspace to use (see the module docstring for the order)."""
    given = explicit or os.environ.get(WORKSPACE_ENV)
    if given:
        root = Path(given).expanduser().resolve()
        if not (root / PARAMS_FILE).is_file():
            raise WorkspaceError(f"{root}: no {PARAMS_FILE} there (run `objreg init {root}`)")
        return Workspace(root)
    here = (start or Path.cwd()).resolve()
    for folder in (here, *here.parents):
        if (folder / PARAMS_FILE).is_file():
            return Workspace(folder)
    raise WorkspaceError(
        f"no {PARAMS_FILE} in {here} or above: run `objreg init` or pass --workspace"
    )


def find_workspace_if_any(explicit: str | Path | None = None) -> Workspace | None:
    """:func:`find_workspace`, or None when none was named and none is found (a command that also
    works outside a workspace, such as ``objreg label``). A named folder that is not one raises."""
    try:
        return find_workspace(explicit)
    except WorkspaceError:
        if explicit is not None or os.environ.get(WORKSPACE_ENV):
            raise
        return None


def git_revision(root: Path) -> str:
    """HEAD of the git repository at ``root`` ("" outside git): the code a run was made with."""
    done = subprocess.run(["git", "rev-parse", "HEAD"], cwd=root, capture_output=True, text=True)
    return done.stdout.strip() if done.returncode == 0 else ""


def process_alive(pid: int) -> bool:
    """Whether process ``pid`` runs on this host (the owner of a record in ``.objreg/``: the
    warm worker, a registration waiting in the queue)."""
    if pid <= 0:  # 0 and -1 would ask about a whole process group or every process
        return False
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:  # alive, someone else's
        return True
    return True
