"""Flows over the versioned dataset: import, export and checkout.

``data recover`` is a plain function, no flow run. ``data status`` and ``data
history`` only read the workspace: they live in :mod:`ml.dataset.report`, without Prefect.
"""

from __future__ import annotations

from pathlib import Path

from prefect import flow

from ml.dataset.versioning import DataRepo
from ml.workspace import Workspace
from tasks.versioning import checkout_data, export_data_coco, import_data, recover_data

FORMATS = ("coco", "yolo", "voc", "labelme", "images")  # images: a folder of background pictures


def _open(root: str) -> tuple[Workspace, DataRepo]:
    ws = Workspace(Path(root))
    params = ws.load_params()
    return ws, DataRepo(ws, params.workspace)


def data_recover(root: str) -> str:
    """Finish or roll back a data change a killed process left half done; say which."""
    _, repo = _open(root)
    outcome = repo.recover()
    if outcome is None:
        return f"nothing to recover: {repo.status().summary()}"
    what = {"kept": "the interrupted change had completed: kept",
            "rolled back": "the interrupted change: rolled back"}[outcome]
    return f"{what}; {repo.status().summary()}"


@flow(name="data-import", flow_run_name="import-{fmt}", log_prints=True)
def data_import(
    root: str,
    source: str,
    fmt: str,
    split: str | None = None,
    session: str | None = None,
    role: str = "known",
) -> str:
    """Import a labelled dataset (COCO JSON file, YOLO / VOC / labelme folder), or a folder of
    background pictures (``fmt`` images, ``role`` background), as one version."""
    if fmt not in FORMATS:
        raise ValueError(f"--format {fmt!r}: choose one of {', '.join(FORMATS)}")
    src = Path(source).expanduser().resolve()
    if not src.exists():
        raise FileNotFoundError(f"{src}: no such file or folder")
    ws, repo = _open(root)
    params = ws.load_params().workspace
    recover_data(ws, params)
    options: dict[str, str] = {"role": role}
    if split:
        options["split"] = split
    name = session or (src.stem if src.is_file() else src.name)
    result = import_data(ws, params, fmt, src, name, options)
    skipped = result["skipped"]
    report = (f"imported {result['images']} images ({result['rows']} rows) as session "
              f"'{name}' -> data version {result['version']}")
    if skipped:
        report += f"; skipped {len(skipped)}: " + "; ".join(str(s) for s in skipped[:5])
    return report


@flow(name="data-checkout", flow_run_name="checkout-{version}", log_prints=True)
def data_checkout(root: str, version: str) -> str:
    """Restore an older data version; recorded as a new git commit."""
    ws, _ = _open(root)
    params = ws.load_params().workspace
    restored = checkout_data(ws, params, version)
    return f"data/ is now at version {restored}"


@flow(name="data-export", log_prints=True)
def data_export(root: str, out_file: str, split: str | None = None) -> str:
    """Write the manifest (or one split) as COCO JSON."""
    ws, _ = _open(root)
    params = ws.load_params().workspace
    counts = export_data_coco(ws, params, Path(out_file), split)
    return f"wrote {out_file}: {counts['images']} images, {counts['annotations']} boxes"
