"""What every benchmark shares: where results go, how a result is written, how a command is timed.

Results are git-ignored (``benchmarks/results/``); the docs quote them with the command that
made them.
"""

from __future__ import annotations

import json
import subprocess
import time
from collections.abc import Iterable, Sequence
from pathlib import Path
from typing import Any

RESULTS = Path(__file__).resolve().parent / "results"
# The real photographs beside the checkout (../shared/data/README.md); never copied in.
SHARED_DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
ETH80 = SHARED_DATA / "eth80"


def write_result(path: Path, result: dict[str, Any], indent: int = 2) -> Path:
    """``result`` as JSON at ``path`` (its folder made); values JSON lacks are written as text."""
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(result, indent=indent, default=str) + "\n")
    return path


def markdown_table(header: Sequence[str], rows: Iterable[Sequence[Any]]) -> str:
    """A Markdown table: ``header``'s cells, then each row's cells (already formatted, or
    anything ``str`` writes as wanted)."""
    lines = ["| " + " | ".join(header) + " |", "|" + "---|" * len(header)]
    lines += ["| " + " | ".join(str(cell) for cell in row) + " |" for row in rows]
    return "\n".join(lines)


def load_version(workspace: Path, ref: str = "champion"):
    """``(model, Workspace, Params)``: the detector ``ref`` (an alias or a version) of the
    workspace at ``workspace``, from its MLflow registry, in eval mode."""
    from ml.registry import load_model
    from ml.tracking import connect
    from ml.workspace import Workspace

    ws = Workspace(Path(workspace))
    params = ws.load_params()
    client = connect(ws.mlflow_tracking_uri(params))
    return load_model(ref, ws, client, params.detector_model), ws, params


def timed_run(args: list[str], env: dict[str, str] | None = None, timeout: float = 3600) -> float:
    """Run a command, its output streaming to this terminal; its wall seconds (raises on failure)."""
    started = time.perf_counter()
    subprocess.run(args, check=True, env=env, timeout=timeout)
    return time.perf_counter() - started


def newest_summary(ws: Path, label: str) -> dict[str, Any]:
    """The newest registration ``summary.json`` of ``label`` in workspace ``ws``."""
    found = sorted((ws / ".objreg" / "runs").glob(f"learn-{label}-*/summary.json"),
                   key=lambda p: p.stat().st_mtime)
    if not found:
        raise RuntimeError(f"no registration summary of {label} in {ws}")
    return json.loads(found[-1].read_text())


def set_params(ws: Path, overrides: list[str], reset: dict[str, Any] | None = None) -> None:
    """Rewrite ``ws``'s params.yaml: the sections of ``reset`` replaced whole, then each
    ``section.key=value`` item of ``overrides`` (the value parsed as YAML)."""
    import yaml

    raw = yaml.safe_load((ws / "params.yaml").read_text())
    raw.update(reset or {})
    for item in overrides:
        key, value = item.split("=", 1)
        section, name = key.split(".", 1)
        raw.setdefault(section, {})[name] = yaml.safe_load(value)
    (ws / "params.yaml").write_text(yaml.safe_dump(raw, sort_keys=False))
