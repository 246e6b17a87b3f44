"""Prefect tasks for the MLflow model registry: register a version, move an alias."""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import task
from prefect.cache_policies import NO_CACHE

from ml.detector.checkpoint import load_checkpoint
from ml.registry import publish_model
from ml.tracking import (
    CHALLENGER,
    CHAMPION,
    connect,
    mark_promoted,
    set_alias,
)


@task(name="register-model", cache_policy=NO_CACHE, retries=2, retry_delay_seconds=[2, 5])
def register_model(
    tracking_uri: str,
    run_id: str,
    model_name: str,
    checkpoint: Path,
    tags: dict[str, str],
    promote: bool,
    description: str = "",
    unknown_rejection: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Register ``checkpoint`` as a new version with its one-line ``description``; alias
    ``champion`` if ``promote``, else ``challenger``. The champion alias only ever moves here,
    after the version exists. ``unknown_rejection`` (a fitted
    :func:`ml.openset.rejection.rejection_rule`) goes into the published sidecar, and its
    threshold into the tag ``unknown_threshold``."""
    client = connect(tracking_uri)
    model = load_checkpoint(checkpoint)  # hash-checked before it is published
    if unknown_rejection is not None:
        model.unknown_rejection = dict(unknown_rejection)
    if model.unknown_rejection:
        tags = {**tags, "unknown_threshold": f"{model.unknown_rejection['threshold']:.4g}"}
    version = publish_model(client, run_id, model, model_name, tags, description)
    alias = CHAMPION if promote else CHALLENGER
    set_alias(client, model_name, alias, version.version)
    if promote:
        mark_promoted(client, model_name, version.version)
    return {"model": model_name, "version": version.version, "alias": alias}
