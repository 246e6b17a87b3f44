"""MLflow: the tracking store, experiments and the model registry (aliases, not stages).

Models are registered as *checkpoint folders* (a plain state dict + a JSON sidecar, see
``ml.detector.checkpoint``) logged as run artifacts under ``model/``; a registry version points at
that folder. Loading a registered model never unpickles anything.

All functions take an explicit :class:`mlflow.MlflowClient` or tracking URI: the fluent API's
active run is thread-local, and Prefect tasks run in worker threads.
"""

from __future__ import annotations

import contextlib
import dataclasses
import numbers
import os
import time
import warnings
from collections.abc import Mapping
from dataclasses import dataclass
from datetime import UTC, datetime
from pathlib import Path

import mlflow
import pandas as pd
from mlflow import MlflowClient
from mlflow.data.dataset import Dataset
from mlflow.entities import DatasetInput, InputTag, Metric
from mlflow.entities.model_registry import ModelVersion
from mlflow.exceptions import MlflowException
from mlflow.utils.mlflow_tags import MLFLOW_DATASET_CONTEXT

from ml.faults import failpoint
from ml.redact import redact

CHAMPION = "champion"
CHALLENGER = "challenger"
PROMOTED_AT = "objreg.promoted_at"
MODEL_ARTIFACT_DIR = "model"
RUN_DESCRIPTION = "mlflow.note.content"  # the tag the MLflow UI shows as a run's description
CELL_TAG = "objreg.cell"  # the robot cell (``workspace.cell``) a run or model version came from

# Offline cell: never phone home.
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.setdefault("DO_NOT_TRACK", "1")


class RegistryError(RuntimeError):
    """A registry lookup failed: no such model, version or alias."""


class TrackingUnavailable(RegistryError):
    """The tracking store did not answer (server down, unreachable, failing)."""


_NOT_FOUND = {"RESOURCE_DOES_NOT_EXIST", "INVALID_PARAMETER_VALUE"}  # what a missing alias raises


def connect(tracking_uri: str) -> MlflowClient:
    """A client for ``tracking_uri``.

    Deliberately not ``mlflow.set_tracking_uri``: that also exports ``MLFLOW_TRACKING_URI``,
    which would then point every later workspace (and every subprocess) at this store.
    """
    return MlflowClient(tracking_uri=tracking_uri, registry_uri=tracking_uri)


# What mlflow.data.from_pandas warns of on every call, with nothing for objreg to change: its
# "" and "file" schemes both register a local source for any path, and it advises floats over
# the manifest's integer columns, which never hold missing values.
_FROM_PANDAS_NOISE = ("The specified dataset source can be interpreted in multiple ways",
                      "Hint: Inferred schema contains integer column")


def manifest_dataset(manifest: pd.DataFrame, source: Path, data_version: str) -> Dataset:
    """The manifest as an MLflow dataset: named and digested by the data version, sourced at
    ``source`` (the workspace's ``data.dvc``)."""
    with _quiet_from_pandas():
        return mlflow.data.from_pandas(manifest, source=str(source),
                                       name=f"data-{data_version[:8]}", digest=data_version[:36])


@contextlib.contextmanager
def _quiet_from_pandas():
    with warnings.catch_warnings():
        for message in _FROM_PANDAS_NOISE:
            warnings.filterwarnings("ignore", message=message, category=UserWarning)
        yield


def log_dataset(client: MlflowClient, run_id: str, dataset: Dataset, context: str) -> None:
    """``mlflow.log_input`` through an explicit client (no fluent active run needed)."""
    tag = InputTag(key=MLFLOW_DATASET_CONTEXT, value=context)
    with _quiet_from_pandas():  # the schema is inferred here, lazily
        entity = dataset._to_mlflow_entity()
    client.log_inputs(run_id, datasets=[DatasetInput(entity, tags=[tag])])


def ensure_store(tracking_uri: str) -> None:
    """Create (and migrate) the store once, so that parallel runs later never race on it."""
    connect(tracking_uri).search_experiments(max_results=1)


def cell_tags(cell: str) -> dict[str, str]:
    """``{objreg.cell: cell}``, or nothing for a workspace that names no cell."""
    return {CELL_TAG: cell} if cell else {}


def is_tracking_server(tracking_uri: str) -> bool:
    """Whether ``tracking_uri`` is an MLflow server (http/https), not a store opened in-process."""
    return tracking_uri.split("://", 1)[0].lower() in ("http", "https")


def ensure_experiment(client: MlflowClient, name: str, artifacts_dir: Path) -> str:
    """The id of experiment ``name``, created if missing: with an absolute artifact location under
    ``artifacts_dir`` for a local store, and with the server's own (its proxied
    ``--artifacts-destination``) for an MLflow server, which other machines must reach too."""
    experiment = client.get_experiment_by_name(name)
    if experiment is not None:
        return experiment.experiment_id
    if is_tracking_server(client.tracking_uri):
        return client.create_experiment(name)
    artifacts_dir.mkdir(parents=True, exist_ok=True)
    location = (artifacts_dir / name).resolve().as_uri()
    return client.create_experiment(name, artifact_location=location)


def create_run(client: MlflowClient, experiment: str, artifacts_dir: Path, run_name: str,
               tags: Mapping[str, str], dataset: Dataset | None = None) -> str:
    """A new run of ``experiment`` (created when missing) named ``run_name`` with ``tags``;
    ``dataset`` is logged as its training dataset. Returns the run id."""
    experiment_id = ensure_experiment(client, experiment, artifacts_dir)
    run = client.create_run(experiment_id, run_name=run_name,
                            tags={"mlflow.runName": run_name, **tags})
    if dataset is not None:
        log_dataset(client, run.info.run_id, dataset, context="training")
    return run.info.run_id


def metric_name(text: str) -> str:
    """``text`` as a part of an MLflow metric name: characters MLflow refuses become ``_``."""
    return "".join(ch if ch.isalnum() or ch in "._-/" else "_" for ch in text)


def log_metrics(client: MlflowClient, run_id: str, metrics: Mapping[str, float]) -> None:
    """Every metric of ``metrics`` at step 0, in one request."""
    stamp = int(time.time() * 1000)
    items = [Metric(key, float(value), stamp, 0) for key, value in metrics.items()]
    for start in range(0, len(items), 1000):  # MLflow's batch limit
        client.log_batch(run_id, metrics=items[start:start + 1000])


EVALUATION_KEYS = ("ap50", "ap50_95", "precision", "recall")


def log_evaluation(client: MlflowClient, run_id: str, prefix: str, summary: Mapping[str, float],
                   per_class: pd.DataFrame | None = None, confusion: pd.DataFrame | None = None) -> None:
    """One evaluation (:class:`ml.evaluation.EvaluationReport`'s parts) under ``prefix``: the
    metrics ``<prefix>/<summary key>``; with ``per_class`` also ``<prefix>/<ap50|ap50_95|
    precision|recall>/<class>`` and the table ``eval/<prefix>_per_class.json``; with
    ``confusion`` the table ``eval/<prefix>_confusion.json``."""
    metrics = {f"{prefix}/{k}": float(v) for k, v in summary.items() if isinstance(v, numbers.Real)}
    if per_class is not None:
        for row in per_class.to_dict("records"):
            metrics.update({f"{prefix}/{key}/{metric_name(str(row['class']))}": float(row[key])
                            for key in EVALUATION_KEYS if key in row})
        client.log_table(run_id, data=per_class, artifact_file=f"eval/{prefix}_per_class.json")
    if confusion is not None:
        client.log_table(run_id, data=confusion.reset_index(), artifact_file=f"eval/{prefix}_confusion.json")
    log_metrics(client, run_id, metrics)


def flatten(mapping: dict, prefix: str = "") -> dict[str, str]:
    """``{"train": {"lr": 0.1}}`` -> ``{"train.lr": "0.1"}`` (MLflow params are flat strings)."""
    flat: dict[str, str] = {}
    for key, value in mapping.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, prefix=f"{name}."))
        else:
            flat[name] = str(value)
    return flat


def log_params(client: MlflowClient, run_id: str, params: dict) -> None:
    """Log a nested params mapping flattened and :func:`redact`-ed; MLflow caps one batch at 100."""
    items = [(k, redact(v, k)) for k, v in flatten(params).items()]
    for start in range(0, len(items), 100):
        chunk = [mlflow.entities.Param(k, v[:6000]) for k, v in items[start : start + 100]]
        client.log_batch(run_id, params=chunk)


@dataclass(frozen=True)
class RegisteredModel:
    """One registry version and where its checkpoint folder lives."""

    name: str
    version: str
    run_id: str
    source: str
    aliases: tuple[str, ...]
    tags: dict[str, str]


def _as_registered(mv: ModelVersion) -> RegisteredModel:
    return RegisteredModel(
        name=mv.name,
        version=str(mv.version),
        run_id=mv.run_id or "",
        source=mv.source,
        aliases=tuple(mv.aliases or ()),
        tags=dict(mv.tags or {}),
    )


def register_checkpoint(
    client: MlflowClient,
    run_id: str,
    model_name: str,
    checkpoint_dir: Path,
    tags: dict[str, str],
    description: str = "",
) -> RegisteredModel:
    """Log ``checkpoint_dir`` as the run's ``model/`` artifacts and register a new version
    (``description``: the version's one line, also set as the run's description)."""
    client.log_artifacts(run_id, str(checkpoint_dir), artifact_path=MODEL_ARTIFACT_DIR)
    try:
        client.get_registered_model(model_name)
    except MlflowException:
        client.create_registered_model(model_name)
    run = client.get_run(run_id)
    cell = cell_tags(run.data.tags.get(CELL_TAG, ""))  # a version names the cell its run did
    mv = client.create_model_version(
        model_name,
        source=f"{run.info.artifact_uri}/{MODEL_ARTIFACT_DIR}",
        run_id=run_id,
        tags={**cell, **{k: str(v) for k, v in tags.items()}},
        description=description or None,
    )
    if description:
        client.set_tag(run_id, RUN_DESCRIPTION, description)
    failpoint("register")
    return _as_registered(client.get_model_version(model_name, mv.version))


def set_alias(client: MlflowClient, model_name: str, alias: str, version: str) -> None:
    client.set_registered_model_alias(model_name, alias, version)


def mark_promoted(client: MlflowClient, model_name: str, version: str) -> None:
    """Record when a version became champion: rollback walks back along these tags."""
    stamp = datetime.now(UTC).isoformat(timespec="microseconds")
    client.set_model_version_tag(model_name, version, PROMOTED_AT, stamp)


def previous_champion(client: MlflowClient, model_name: str) -> RegisteredModel:
    """The version promoted most recently before the current champion."""
    current = get_version(client, model_name, CHAMPION)
    since = current.tags.get(PROMOTED_AT, "")
    earlier = [v for v in list_versions(client, model_name)
               if v.version != current.version and PROMOTED_AT in v.tags
               and v.tags[PROMOTED_AT] < since]
    if not earlier:
        raise RegistryError(f"no version of '{model_name}' was champion before v{current.version}")
    return max(earlier, key=lambda v: v.tags[PROMOTED_AT])


def get_version(client: MlflowClient, model_name: str, ref: str) -> RegisteredModel:
    """``ref`` is an alias (``champion``) or a version number (``3``)."""
    try:
        if ref.isdigit():
            mv = client.get_model_version(model_name, ref)
        else:
            mv = client.get_model_version_by_alias(model_name, ref)
    except MlflowException as err:
        if err.error_code not in _NOT_FOUND:
            raise _unavailable(client, err) from None
        what = f"version {ref}" if ref.isdigit() else f"alias '{ref}'"
        hint = " (run `objreg train-base`)" if ref == CHAMPION else ""
        raise RegistryError(f"model '{model_name}' has no {what}{hint}") from None
    return _as_registered(mv)


def _unavailable(client: MlflowClient, err: MlflowException) -> TrackingUnavailable:
    """The one line for a registry that failed to answer: where it is, and why (redacted)."""
    return TrackingUnavailable(f"MLflow at {redact(client._registry_uri)} did not answer: "
                               f"{redact(' '.join(str(err).split()))[:240]}")


def list_versions(client: MlflowClient, model_name: str) -> list[RegisteredModel]:
    """All versions of ``model_name``, newest first (empty when it was never registered).

    Raises:
        TrackingUnavailable: the registry did not answer.
    """
    try:
        versions = client.search_model_versions(f"name='{model_name}'")
        if not versions:
            return []
        registered = client.get_registered_model(model_name)
    except MlflowException as err:
        raise _unavailable(client, err) from None
    # search results carry no aliases; the registered model holds them
    aliases: dict[str, list[str]] = {}
    for alias, version in (registered.aliases or {}).items():
        aliases.setdefault(str(version), []).append(alias)
    found = [
        dataclasses.replace(_as_registered(mv), aliases=tuple(sorted(aliases.get(str(mv.version), []))))
        for mv in versions
    ]
    return sorted(found, key=lambda m: int(m.version), reverse=True)


def download_checkpoint(client: MlflowClient, model: RegisteredModel, dest: Path) -> Path:
    """Download a registered version's checkpoint folder into ``dest``; returns the folder."""
    dest.mkdir(parents=True, exist_ok=True)
    local = mlflow.artifacts.download_artifacts(
        artifact_uri=model.source, dst_path=str(dest), tracking_uri=client.tracking_uri
    )
    return Path(local)
