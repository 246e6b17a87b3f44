"""Prefect tasks for the MLflow model registry: register a version, move an alias."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import task
from prefect.cache_policies import NO_CACHE

from ml.registry import register_detector
from ml.tracking import connect


@task(name="register-model", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=[2, 5])
def register_model(tracking_uri: str, run_id: str, model_name: str, checkpoint: Path,
                   tags: dict[str, str], promote: bool, description: str = "",
                   unknown_rejection: dict[str, Any] | None = None) -> dict[str, Any]:
    """:func:`ml.registry.register_detector`: a new version, ``champion`` if ``promote``, else
    ``challenger``."""
    return register_detector(connect(tracking_uri), run_id, model_name, checkpoint, tags, promote,
                             description, unknown_rejection)
