"""Model references: ``champion`` / ``challenger`` (aliases), ``3`` (a version) or a checkpoint path.

:func:`resolve_checkpoint` turns a reference into a local weights file (downloading a registered
version once into ``.objreg/models/``); :func:`load_model` also loads it;
:func:`register_detector` publishes a new version and moves its alias. The gates that decide
whether a candidate becomes ``champion`` are :mod:`ml.gates`.
"""

from __future__ import annotations

import os
import shutil
import tempfile
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mlflow import MlflowClient

from ml.tracking import (
    CHALLENGER,
    CHAMPION,
    RegisteredModel,
    download_checkpoint,
    get_version,
    mark_promoted,
    register_checkpoint,
    set_alias,
)
from ml.workspace import Workspace

if TYPE_CHECKING:  # torch is imported only to load a model: resolving a reference stays quick
    from ml.detector.model import Detector

WEIGHTS_FILE = "model.pt"


def _looks_like_path(ref: str) -> bool:
    return ref.endswith(".pt") or "/" in ref or Path(ref).exists()


def resolve_checkpoint(
    ref: str, ws: Workspace, client: MlflowClient, model_name: str
) -> tuple[Path, RegisteredModel | None]:
    """The weights file for ``ref`` and the registry version it came from (None for a path)."""
    if _looks_like_path(ref):
        path = Path(ref).expanduser().resolve()
        if path.is_dir():
            path = path / WEIGHTS_FILE
        if not path.is_file():
            raise FileNotFoundError(f"{path}: no such checkpoint")
        return path, None
    version = get_version(client, model_name, ref)
    cache = ws.state_dir / "models" / f"{model_name}-v{version.version}"
    weights = cache / WEIGHTS_FILE
    if not weights.is_file():
        _download_into(client, version, cache)
    return weights, version


def _download_into(client: MlflowClient, version: RegisteredModel, cache: Path) -> None:
    """Download next to ``cache`` first, then rename: a killed download leaves no half folder,
    and registrations fetching the same version at once (threads too) each use their own."""
    cache.parent.mkdir(parents=True, exist_ok=True)
    partial = Path(tempfile.mkdtemp(prefix=f".{cache.name}.", suffix=".partial", dir=cache.parent))
    try:
        folder = download_checkpoint(client, version, partial)
        try:
            os.rename(folder, cache)  # fails onto a folder that has files: never deletes one
        except OSError:
            if (cache / WEIGHTS_FILE).is_file():
                return  # another download finished first; the caller may be reading it now
            os.rename(cache, partial / "stale")  # a broken leftover: set aside, not deleted in place
            os.rename(folder, cache)
    finally:
        shutil.rmtree(partial, ignore_errors=True)


def load_model(ref: str, ws: Workspace, client: MlflowClient, model_name: str) -> Detector:
    """Load the detector ``ref`` names (hash-checked, never unpickled), in eval mode."""
    from ml.detector.checkpoint import load_checkpoint

    weights, _ = resolve_checkpoint(ref, ws, client, model_name)
    return load_checkpoint(weights)


def publish_model(client: MlflowClient, run_id: str, model: Detector, model_name: str,
                  tags: dict[str, str], description: str = "") -> RegisteredModel:
    """Save ``model`` as ``model.pt`` + sidecar (its extra: the run id and ``tags``) and register
    it as a new version of ``model_name`` under ``run_id``: the layout every version has."""
    from ml.detector.checkpoint import save_checkpoint

    with tempfile.TemporaryDirectory() as folder:
        save_checkpoint(model, Path(folder) / WEIGHTS_FILE, extra={"run_id": run_id, **tags})
        return register_checkpoint(client, run_id, model_name, Path(folder), tags, description)


def register_and_alias(client: MlflowClient, run_id: str, model: Detector, model_name: str,
                       tags: dict[str, str], alias: str | None, description: str = "") -> RegisteredModel:
    """:func:`publish_model`, then point ``alias`` at the new version (None: no alias). The
    champion alias only ever moves here, after the version exists, and a promotion is stamped
    (:func:`ml.tracking.mark_promoted`: rollback walks back along those stamps)."""
    version = publish_model(client, run_id, model, model_name, tags, description)
    if alias is not None:
        set_alias(client, model_name, alias, version.version)
    if alias == CHAMPION:
        mark_promoted(client, model_name, version.version)
    return version


def register_detector(client: MlflowClient, run_id: str, model_name: str, checkpoint: Path,
                      tags: dict[str, str], promote: bool, description: str = "",
                      unknown_rejection: dict[str, Any] | None = None) -> dict[str, str]:
    """Register the detector ``checkpoint`` (hash-checked on load) as a new version with its
    one-line ``description``, aliased ``champion`` if ``promote``, else ``challenger``.
    ``unknown_rejection`` (a fitted :func:`ml.openset.rejection.rejection_rule`) goes into the
    published sidecar, and its threshold into the tag ``unknown_threshold``. Returns ``{"model",
    "version", "alias"}``."""
    from ml.detector.checkpoint import load_checkpoint

    model = load_checkpoint(checkpoint)
    if unknown_rejection is not None:
        model.unknown_rejection = dict(unknown_rejection)
    if model.unknown_rejection:
        tags = {**tags, "unknown_threshold": f"{model.unknown_rejection['threshold']:.4g}"}
    alias = CHAMPION if promote else CHALLENGER
    version = register_and_alias(client, run_id, model, model_name, tags, alias, description)
    return {"model": model_name, "version": version.version, "alias": alias}
