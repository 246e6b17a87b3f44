"""Ingest: a new object's captures -> validated, normalised views (step 1 of learn-object).

Public API:

- :func:`validate_label` (label, existing, update=False, max_chars) -> the label, or
  :class:`IngestError`; :func:`new_session_id`, :func:`check_session_id`.
- :func:`ingest_captures` (front, back, staging, quarantine, params, session_id, progress)
  -> :class:`IngestResult`; :func:`ingest_into_workspace` does the same with a workspace's
  ``.objreg/staging`` and ``.objreg/quarantine``.
- :func:`precheck_captures` (front, back, params): the cheap whole-folder checks, before a run.
- :func:`capture_from_camera` (device, frames, interval_s, out_dir, progress) -> frame paths.
- :func:`collect_captures`, :func:`decode` and :func:`measure` / :func:`judge` for the parts.

Every failure is an :class:`IngestError` with a one-line message; a bad *file* is never an
error, it is quarantined with its reason (:mod:`ml.ingest.pipeline` has the folder layouts).
"""

from __future__ import annotations

from pathlib import Path

from ml.config import IngestParams
from ml.ingest.camera import capture_from_camera
from ml.ingest.checks import BadImage, Decoded, Quality, decode, judge, measure, work_copy
from ml.ingest.collect import Capture, Collected, collect_captures
from ml.ingest.errors import IngestError
from ml.ingest.label import check_session_id, new_session_id, slug, validate_label
from ml.ingest.pipeline import (
    ACCEPTED_COLUMNS,
    QUARANTINE_COLUMNS,
    IngestResult,
    ProgressFn,
    ingest_captures,
    precheck_captures,
)
from ml.workspace import Workspace


def ingest_into_workspace(
    workspace: Workspace,
    front: str | Path,
    back: str | Path | None,
    params: IngestParams,
    session_id: str,
    progress: ProgressFn | None = None,
) -> IngestResult:
    """:func:`ingest_captures` into ``workspace.staging_dir`` / ``workspace.quarantine_dir``."""
    return ingest_captures(front, back, workspace.staging_dir, workspace.quarantine_dir, params,
                           session_id, progress)


__all__ = [
    "ACCEPTED_COLUMNS",
    "QUARANTINE_COLUMNS",
    "BadImage",
    "Capture",
    "Collected",
    "Decoded",
    "IngestError",
    "IngestResult",
    "Quality",
    "capture_from_camera",
    "precheck_captures",
    "check_session_id",
    "collect_captures",
    "decode",
    "ingest_captures",
    "ingest_into_workspace",
    "judge",
    "measure",
    "new_session_id",
    "slug",
    "validate_label",
    "work_copy",
]
