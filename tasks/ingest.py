"""Prefect tasks over :mod:`ml.ingest` (step 1 of learn-object). Thin wrappers: the logic lives
in ``ml/``. They read folders that change and write files, so none is cached (``NO_CACHE``)."""

from __future__ import annotations

from pathlib import Path

from prefect import task
from prefect.artifacts import create_table_artifact
from prefect.cache_policies import NO_CACHE

from ml.config import IngestParams
from ml.ingest import IngestResult, capture_from_camera, ingest_into_workspace
from ml.progress import progress_bar
from ml.workspace import Workspace

QUARANTINE_ARTIFACT = "ingest-quarantine"


def quarantine_table(result: IngestResult) -> list[dict[str, str]]:
    """Rows of the quarantine artifact: file, check, reason (one row saying none, if none)."""
    if result.quarantined.empty:
        return [{"file": "-", "check": "-", "reason": f"nothing quarantined ({result.n_accepted} accepted)"}]
    return [{"file": r.file, "check": r.check, "reason": r.reason}
            for r in result.quarantined.itertuples()]


@task(name="ingest-captures", cache_policy=NO_CACHE)
def ingest_captures_task(workspace: Workspace, captures: Path, captures_back: Path | None,
                         params: IngestParams, session_id: str,
                         artifact_key: str | None = QUARANTINE_ARTIFACT) -> IngestResult:
    """Validate and stage a capture session into ``workspace`` (:func:`ml.ingest.ingest_captures`)
    and publish what was quarantined as a Prefect table artifact (``artifact_key``; None: none)."""
    with progress_bar(f"ingest {session_id}") as progress:
        result = ingest_into_workspace(workspace, captures, captures_back, params, session_id, progress)
    if artifact_key is not None:
        create_table_artifact(quarantine_table(result), key=artifact_key,
                              description=f"ingest {session_id}: {result.summary()}")
    return result


@task(name="capture-camera", cache_policy=NO_CACHE)
def capture_camera(device: int | str, out_dir: Path, params: IngestParams, side: str = "front") -> list[Path]:
    """``params.camera_frames`` frames from ``device`` every ``camera_interval_s`` into ``out_dir``."""
    with progress_bar(f"camera {device} ({side})") as progress:
        return capture_from_camera(device, params.camera_frames, params.camera_interval_s, out_dir,
                                   progress=progress, side=side)
