"""Cells that share one model: one registration at a time across machines, on the champion's data.

A workspace shares its model when it names a cell and ``registry.model_per_cell`` is false. Its
registrations and base trainings then

- hold the model's slot, a Prefect *global concurrency limit* of 1 named after the model, on the
  Prefect server every cell talks to (a file lock holds only one machine). The slot is a lease:
  a cell killed while holding it frees it within :data:`LEASE_S`;
- first check out the data version the champion was trained on (its ``data_version`` tag),
  fetched from the shared DVC remote when this cell lacks it, so a cell learns on top of what
  the other cells taught the champion, and the champion keeps every class.

A cell with its own model, or a workspace with no cell, skips both (its file lock suffices).
"""

from __future__ import annotations

import os
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import TYPE_CHECKING

from ml.config import Params
from ml.workspace import Workspace

if TYPE_CHECKING:  # the CLI's request check imports this module: no MLflow, no DVC at import
    from ml.dataset.versioning import DataRepo

# Renewed while held; what a killed holder keeps the others waiting, at most. 60 s is also the
# shortest a Prefect 3 server grants (a shorter one is refused: 422, lease_duration >= 60).
LEASE_S = 60.0


class CellsError(RuntimeError):
    """Sharing a model needs what this workspace lacks (a Prefect server)."""


def shares_model(params: Params) -> bool:
    """Whether this workspace is one of several cells registering into one model."""
    return bool(params.workspace.cell) and not params.registry.model_per_cell


def slot_name(model_name: str) -> str:
    return f"objreg-model-{model_name}"


def require_prefect_server(params: Params) -> None:
    """Raises :class:`CellsError` when this workspace shares a model or trains on a trainer, but
    no Prefect server is set (a temporary one would be this process's alone: it would hold no
    other cell back, and no trainer's worker polls it), or trains on a trainer without a DVC
    remote (the trainer gets the views from there)."""
    server = bool(os.environ.get("PREFECT_API_URL"))
    if shares_model(params) and not server:
        raise CellsError(f"cell {params.workspace.cell!r} shares model {params.detector_model!r}: "
                         "that needs the Prefect server all cells use (workspace.prefect_api_url)")
    trainer = params.workspace.trainer
    if trainer and not server:
        raise CellsError(f"training on trainer {trainer!r} needs the Prefect server its worker "
                         "polls (workspace.prefect_api_url)")
    if trainer and not params.workspace.dvc_remote.strip():
        raise CellsError(f"training on trainer {trainer!r} needs a DVC remote that both reach "
                         "(workspace.dvc_remote)")


@contextmanager
def model_slot(params: Params, timeout_s: float, say=print) -> Iterator[float]:
    """Hold the shared model's slot for the block; yields the seconds spent waiting for it (0 and
    no slot at all when the model is not shared).

    Raises:
        CellsError: no Prefect server is configured (a temporary one is this process's alone).
        TimeoutError: another cell held the slot for ``timeout_s``.
    """
    if not shares_model(params):
        yield 0.0
        return
    require_prefect_server(params)
    say(f"cell {params.workspace.cell}: taking the slot of shared model {params.detector_model}")
    with held_slot(slot_name(params.detector_model), timeout_s) as waited:
        if waited >= 1:
            say(f"cell {params.workspace.cell}: another cell held {params.detector_model} for {waited:.0f} s")
        yield waited


@contextmanager
def held_slot(name: str, timeout_s: float) -> Iterator[float]:
    """Hold the one slot of Prefect global concurrency limit ``name`` (made when missing) for the
    block, as a lease renewed while held (a holder killed frees it within :data:`LEASE_S`);
    yields the seconds spent waiting for it.

    Raises:
        TimeoutError: another holder kept it for ``timeout_s``.
    """
    from prefect.concurrency.sync import concurrency

    ensure_limit(name)
    started = time.monotonic()
    with concurrency(name, occupy=1, timeout_seconds=timeout_s, lease_duration=LEASE_S, strict=True):
        yield time.monotonic() - started


def ensure_limit(name: str) -> None:
    """A global concurrency limit of one slot named ``name`` on the Prefect server (two machines
    creating it at once: one wins, both use it)."""
    from prefect.client.orchestration import get_client
    from prefect.exceptions import ObjectAlreadyExists, ObjectNotFound

    with get_client(sync_client=True) as client:
        try:
            client.read_global_concurrency_limit_by_name(name)
        except ObjectNotFound:
            from prefect.client.schemas.actions import GlobalConcurrencyLimitCreate

            try:
                client.create_global_concurrency_limit(GlobalConcurrencyLimitCreate(name=name, limit=1))
            except ObjectAlreadyExists:
                pass


def follow_champion_data(ws: Workspace, params: Params, repo: DataRepo, say=print) -> str | None:
    """In a shared model's cell, check out the data version its champion was trained on; returns
    that version when it differed (None: nothing to do, or no champion yet)."""
    if not shares_model(params):
        return None
    from ml.tracking import CELL_TAG, CHAMPION, RegistryError, TrackingUnavailable, connect, get_version

    try:
        champion = get_version(connect(ws.mlflow_tracking_uri(params)), params.detector_model, CHAMPION)
    except TrackingUnavailable:
        raise
    except RegistryError:
        return None  # no champion yet: the plant's first base training
    version = champion.tags.get("data_version", "")
    if not version or version == repo.current_version():
        return None
    from tasks.versioning import checkout_data

    cell = champion.tags.get(CELL_TAG, "?")
    say(f"champion v{champion.version} (cell {cell}) was trained on data {version[:8]}: checking it out")
    checkout_data(ws, params.workspace, version)
    return version
