"""``objreg models`` and ``objreg rollback``: read and move the registry's aliases.

Rolling back is moving ``champion`` to the version promoted before it; nothing is deleted, and
the edge bundle / detection commands follow the alias.
"""

from __future__ import annotations

from ml.config import Params
from ml.tracking import CHAMPION, connect, get_version, list_versions, previous_champion, set_alias
from ml.workspace import Workspace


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
