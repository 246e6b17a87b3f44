"""Prefect task: export a registered detector version as an FPGA bundle and attach it to MLflow."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import pandas as pd
from prefect import task
from prefect.cache_policies import NO_CACHE

from ml.config import ExportParams
from ml.export.publish import export_version
from ml.tracking import connect


@task(name="export-fpga-bundle", cache_policy=NO_CACHE)
def export_fpga_bundle(tracking_uri: str, model_name: str, version: str | None, out_dir: Path,
                       export_params: ExportParams, manifest: pd.DataFrame, data_root: Path,
                       data_version: str, checkpoint: Path | None = None) -> dict[str, Any]:
    """:func:`ml.export.publish.export_version`: the bundle, INT8-calibrated and DPU-checked,
    attached to the version's run and tags (not with a local ``checkpoint``)."""
    return export_version(connect(tracking_uri), model_name, version, out_dir, export_params,
                          manifest, data_root, data_version, checkpoint)
