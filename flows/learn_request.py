"""The learn-object request, checked before anything changes (stage 1 of ``learn-object``).

No Prefect and no torch at import: ``objreg learn`` refuses a bad request in about a second,
before it starts a flow run (and an ephemeral Prefect server).
"""

from __future__ import annotations

import hashlib
import json
import time
from pathlib import Path
from typing import Any

from flows.cells import require_prefect_server
from ml.config import Params, with_overrides
from ml.dataset.fsutil import folder_bytes, free_space_problem
from ml.dataset.versioning import DataRepo
from ml.learn.request import LearnRequest
from ml.workspace import Workspace

SUMMARY_FILE = "summary.json"  # in .objreg/runs/learn-<session>/: what the registration did


class LearnError(ValueError):
    """The request cannot be carried out (bad label, captures, budget, no champion ...)."""


def request_params(ws: Workspace, time_budget_s: float | None, replay: str | None, freeze: str | None,
            export: bool | None) -> Params:
    params = ws.load_params()
    learn = {k: v for k, v in {"time_budget_s": time_budget_s, "replay": replay,
                               "freeze": freeze}.items() if v is not None}
    overrides: dict[str, dict[str, Any]] = {"learn": learn} if learn else {}
    if export is not None:
        overrides["export"] = {"enabled": bool(export)}
    return with_overrides(params, overrides) if overrides else params


def find_champion(ws: Workspace, params: Params) -> tuple[Path, dict[str, str]]:
    """The champion's weights file and ``{"model", "version", "classes"}``; LearnError when none."""
    from ml.registry import resolve_checkpoint
    from ml.tracking import RegistryError, TrackingUnavailable, connect

    name = params.detector_model
    client = connect(ws.mlflow_tracking_uri(params))
    try:
        path, version = resolve_checkpoint("champion", ws, client, name)
    except TrackingUnavailable as err:
        raise LearnError(f"{err} (after {params.workspace.service_retries} retries); nothing was "
                         "changed") from None
    except RegistryError as err:
        raise LearnError(f"no champion yet ({_brief(err)})") from None
    except Exception as err:  # noqa: BLE001 - a download or file problem: one line, not a trace
        raise LearnError(f"the champion could not be fetched ({_brief(err)})") from None
    classes = version.tags.get("classes", "")
    return path, {"model": name, "version": str(version.version),
                  "classes": classes.split(",") if classes else []}


def _brief(err: BaseException) -> str:
    return " ".join(str(err).split())[:160] or type(err).__name__


def session_id(label: str, folders: list[Path]) -> str:
    """``<label slug>-<8 hex>`` from the label and the captures' names and sizes: the same
    captures give the same id, so a rerun after a crash continues instead of adding twice."""
    from ml.ingest import slug

    digest = hashlib.sha256(label.encode())
    for folder in folders:
        if folder.is_dir():
            for path in sorted(p for p in folder.rglob("*") if p.is_file()):
                digest.update(f"{path.relative_to(folder).as_posix()}:{path.stat().st_size}\n".encode())
    return f"{slug(label) or 'object'}-{digest.hexdigest()[:8]}"


def check_label(ws: Workspace, params: Params, label: str, captures: Path, back: Path | None,
           update: bool, repo: DataRepo) -> tuple[str, bool]:
    """``(label, resuming)``. Resuming: the label is a class because this very session's views
    are already stored, but no champion knows it yet (an interrupted registration): train on."""
    from ml.ingest import IngestError, validate_label

    names = repo.classes().names
    try:
        return validate_label(label, names, update=update, max_chars=params.ingest.max_label_chars), False
    except IngestError:
        if update or label not in names:
            raise
        if not (repo.manifest()["session"] == session_id(label, [p for p in (captures, back) if p])).any():
            raise
        try:
            if label in find_champion(ws, params)[1]["classes"]:
                raise  # registered already: nothing to resume
        except LearnError:
            pass  # no champion: the flow says so next
        return label, True


def check_request(request: LearnRequest, champion: bool = True) -> str:
    """Stage 1 without Prefect (the CLI calls it before starting a flow run): raises the
    request's first problem as a one-line error; returns the label as it will be stored.
    ``champion=False`` leaves the champion lookup (and the disk check, which needs its size) to
    the flow: a warm worker has MLflow imported, this process would need seconds for it."""
    r = request
    ws = Workspace(Path(r.workspace))
    params = request_params(ws, r.time_budget_s, r.replay, r.freeze, r.export)
    require_prefect_server(params)
    repo = DataRepo(ws, params.workspace)
    if r.camera is None:
        front, back = capture_folders(ws, params, r.label, r.captures, r.captures_back, None)
        folders = [p for p in (front, back) if p]
    else:  # the frames do not exist yet: the flow checks the disk again once they do
        front, back, folders = Path("."), None, []
    label, _ = check_label(ws, params, r.label, front, back, r.update, repo)
    if r.camera is None:
        from ml.ingest import precheck_captures

        precheck_captures(front, back, params.ingest)  # an empty or undecodable folder: refused now
    if champion:
        check_disk(ws, params, folders, find_champion(ws, params)[0])
    return label


def check_disk(ws: Workspace, params: Params, folders: list[Path], champion_path: Path) -> None:
    """Refuse to start without room for what a registration writes: the captures twice
    (staging, data/), the model four times (checkpoints, registry) and ``min_free_mb``."""
    need = (2 * folder_bytes(folders) + 4 * champion_path.stat().st_size
            + params.workspace.min_free_mb * 1e6)
    problem = free_space_problem(ws.root, need, "this registration (workspace.min_free_mb "
                                 f"{params.workspace.min_free_mb:g} included)")
    if problem:
        raise LearnError(f"{problem}; nothing was changed")


def capture_folders(ws: Workspace, params: Params, label: str, captures: str | None,
                     captures_back: str | None, camera: str | None) -> tuple[Path, Path | None]:
    if camera is not None:
        if captures is not None:
            raise LearnError("give --captures or --camera, not both")
        from ml.ingest import slug
        from tasks.ingest import capture_camera

        folder = ws.state_dir / "captures" / f"{slug(label) or 'object'}-{time.strftime('%Y%m%dT%H%M%S')}"
        device: int | str = int(camera) if camera.isdigit() else camera
        capture_camera(device, folder / "front", params.ingest)
        return folder / "front", None
    if captures is None:
        raise LearnError("no captures: give --captures DIR or --camera N")
    folders = [Path(c).expanduser() for c in (captures, captures_back) if c]
    for folder in folders:
        if not folder.is_dir():
            problem = "not a folder" if folder.exists() else "no such folder"
            raise LearnError(f"{folder}: {problem}")
    return folders[0], folders[1] if len(folders) > 1 else None


def completed_registration(request: LearnRequest, label: str, since: float) -> dict[str, Any] | None:
    """The summary a registration of ``request``'s captures wrote after ``since`` (epoch
    seconds), or None. When the flow call failed, this tells whether the registration itself
    had completed (the Prefect API went away before the run's final state was recorded).
    ``label`` as :func:`check_request` returned it."""
    if request.captures is None:
        return None
    folders = [Path(c).expanduser() for c in request.folders]
    path = Workspace(Path(request.workspace)).runs_dir / f"learn-{session_id(label, folders)}" / SUMMARY_FILE
    try:
        if path.stat().st_mtime < since:
            return None
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return None
