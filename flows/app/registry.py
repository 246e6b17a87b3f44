"""``objreg models``, ``objreg rollback`` and ``objreg promote``: read and move the registry's
aliases.

Rolling back is moving ``champion`` to the version promoted before it; promoting puts a version
the gate held back into service, knowingly: the operator's reason stays on the version, and the
next registration is primed as after a promotion by the gate. Nothing is deleted, and the edge
bundle / detection commands follow the alias.
"""

from __future__ import annotations

from mlflow import MlflowClient

from ml.config import Params
from ml.tracking import (
    CHALLENGER,
    CHAMPION,
    RegistryError,
    connect,
    get_version,
    list_versions,
    mark_promoted,
    previous_champion,
    set_alias,
)
from ml.workspace import Workspace

PROMOTE_REASON = "objreg.promote_reason"  # the operator's words, on a version put into service by hand
PROMOTED_OVER = "objreg.promoted_over"  # the champion it replaced


def list_models(ws: Workspace, params: Params) -> str:
    """One line per registered detector version, newest first."""
    name = params.detector_model
    versions = list_versions(connect(ws.mlflow_tracking_uri(params)), name)
    if not versions:
        return f"no versions of '{name}' yet (run `objreg train-base`)"
    lines = [f"{name}:"]
    for v in versions:
        aliases = ",".join(v.aliases) or "-"
        classes = v.tags.get("classes", "")
        lines.append(f"  v{v.version:<4} {aliases:<22} data {v.tags.get('data_version', '')[:8]}  "
                     f"{v.tags.get('kind', '')}  [{classes}]")
    return "\n".join(lines)


def rollback(ws: Workspace, params: Params, to: str | None) -> str:
    """Move ``champion`` to version ``to``, or to the previously promoted version."""
    client = connect(ws.mlflow_tracking_uri(params))
    name = params.detector_model
    current = get_version(client, name, CHAMPION)
    target = get_version(client, name, to) if to else previous_champion(client, name)
    if target.version == current.version:
        return f"v{current.version} is already {CHAMPION}"
    set_alias(client, name, CHAMPION, target.version)
    return f"{CHAMPION}: v{current.version} -> v{target.version}"


def promote(ws: Workspace, params: Params, version: str, reason: str) -> str:
    """Make ``version`` champion although its gate held it back: the operator's ``reason`` is
    kept on the version (tag ``objreg.promote_reason``, and in its description), with the
    champion it replaced; the rollback stamps are set as for any promotion."""
    reason = " ".join(reason.split())
    if not reason:
        raise RegistryError("promote: say why (--reason \"...\"): the reason is kept on the version")
    if not version.isdigit():
        raise RegistryError(f"promote: '{version}' is not a version number (see `objreg models`)")
    client = connect(ws.mlflow_tracking_uri(params))
    name = params.detector_model
    target = get_version(client, name, version)
    try:
        current = get_version(client, name, CHAMPION).version
    except RegistryError:
        current = None
    if current == target.version:
        return f"v{target.version} is already {CHAMPION}"
    client.set_model_version_tag(name, target.version, PROMOTE_REASON, reason)
    client.set_model_version_tag(name, target.version, PROMOTED_OVER, current or "")
    described = client.get_model_version(name, target.version).description or ""
    client.update_model_version(name, target.version,
                                description=f"{described}; put into service by the operator: {reason}")
    set_alias(client, name, CHAMPION, target.version)
    mark_promoted(client, name, target.version)
    if CHALLENGER in target.aliases:
        client.delete_registered_model_alias(name, CHALLENGER)
    return (f"{CHAMPION}: v{current or '-'} -> v{target.version} (reason kept on the version: {reason})"
            f"; {_prime_next_registration(ws, params, client, target.version)}")


def _prime_next_registration(ws: Workspace, params: Params, client: MlflowClient, version: str) -> str:
    """What a promoted registration does after registering (:func:`ml.learn.prime.prime_next_registration`),
    for a version put into service by hand, in words. A failure is said, never raised: the
    promotion stands, and the next registration then chooses its replay itself."""
    # torch and DVC's helpers, seconds to import: only here, not for `objreg models` or `rollback`
    from ml.dataset.versioning import DataRepo
    from ml.detector.checkpoint import read_sidecar
    from ml.learn.prime import prime_next_registration
    from ml.registry import resolve_checkpoint

    try:
        path, _ = resolve_checkpoint(version, ws, client, params.detector_model)
        primed = prime_next_registration(ws.replay_memory_file, DataRepo(ws, params.workspace).manifest(),
                                         read_sidecar(path)["classes"], params.learn, path, version,
                                         ws.data_dir, ws.feature_cache_dir, params.train.seed,
                                         params.train.hflip)
    except Exception as err:  # noqa: BLE001 - a head start must not undo a promotion
        return f"the next registration was not primed: {err}"
    return (f"the next registration primed: replay memory of {primed['replay_classes']} classes, "
            f"{primed['body_maps_computed']} body maps, {primed['seconds']:.1f} s")
