"""Export a registered detector version as an FPGA bundle and attach the bundle to MLflow."""

from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path
from typing import Any

import pandas as pd
from mlflow import MlflowClient

from ml.config import ExportParams
from ml.detector.checkpoint import load_checkpoint, read_sidecar
from ml.export.bundle import export_bundle
from ml.export.calibration import calibration_images, edge_matches_torch
from ml.export.dpu_check import describe
from ml.progress import progress_bar
from ml.registry import WEIGHTS_FILE
from ml.tracking import RegisteredModel, download_checkpoint, get_version

BUNDLE_ARTIFACT_DIR = "fpga"  # under the version's run: fpga/v<version>/
BUNDLE_TAG, DPU_TAG = "fpga_bundle", "fpga_dpu_check"


def export_version(client: MlflowClient, model_name: str, version: str | None, out_dir: Path,
                   export_params: ExportParams, manifest: pd.DataFrame, data_root: Path,
                   data_version: str, checkpoint: Path | None = None) -> dict[str, Any]:
    """Export ``model_name`` ``version`` (a number or an alias) into the bundle ``out_dir``.

    Calibrates INT8 on ``export_params.calibration_images`` training images of ``manifest``
    (paths relative to ``data_root``, data version ``data_version``), checks the FP32 edge
    runtime against the torch model on a few of them, then logs the bundle as artifacts
    ``fpga/v<version>/`` of the version's run and tags the version with ``fpga_bundle`` (that
    artifact URI) and ``fpga_dpu_check`` (``clean`` or ``N violations``). With ``checkpoint``
    (a local model file) instead of a version, nothing is attached.

    Returns a JSON-able dict: ``bundle``, ``model_version``, ``data_version``, ``dpu_passed``,
    ``dpu_violations``, ``dpu_report`` (one line per violation), ``fp32_match``, ``artifact_uri``,
    ``seconds``.
    """
    started = time.perf_counter()
    registered = get_version(client, model_name, version) if checkpoint is None else None
    with tempfile.TemporaryDirectory() as tmp:
        weights = checkpoint or download_checkpoint(client, registered, Path(tmp)) / WEIGHTS_FILE
        model = load_checkpoint(weights)
        sha = read_sidecar(weights).get("sha256", "")
    images = calibration_images(manifest, data_root, export_params.calibration_images)
    info = {"name": model_name, "version": registered.version if registered else None,
            "run_id": registered.run_id if registered else None, "checkpoint_sha256": sha}
    out_dir = Path(out_dir)
    with progress_bar("export (FP32, INT8 fine-tune, INT8, DPU check)") as progress:
        bundle = export_bundle(model, out_dir, export_params, images, data_version=data_version,
                               model_info=info, progress=progress)
    report = json.loads((out_dir / bundle["dpu_report"]["file"]).read_text(encoding="utf-8"))
    dpu = bundle["dpu_report"]
    return {
        "bundle": str(out_dir), "model_version": info["version"], "data_version": data_version,
        "dpu_passed": dpu["passed"], "dpu_violations": dpu["violations"],
        "dpu_report": [describe(part) for part in report["parts"]],
        "fp32_match": edge_matches_torch(model, out_dir, images[:4]),
        "artifact_uri": attach_bundle(client, registered, out_dir, dpu["violations"]) if registered else None,
        "seconds": round(time.perf_counter() - started, 1),
    }


def attach_bundle(client: MlflowClient, registered: RegisteredModel, bundle: Path, violations: int) -> str:
    """Log ``bundle`` as artifacts ``fpga/v<version>/`` of the version's run and tag the version
    with their URI and the DPU check's verdict; returns the URI."""
    path = f"{BUNDLE_ARTIFACT_DIR}/v{registered.version}"
    client.log_artifacts(registered.run_id, str(bundle), artifact_path=path)
    artifact_uri = f"{client.get_run(registered.run_id).info.artifact_uri}/{path}"
    client.set_model_version_tag(registered.name, registered.version, BUNDLE_TAG, artifact_uri)
    client.set_model_version_tag(registered.name, registered.version, DPU_TAG,
                                 "clean" if not violations else f"{violations} violations")
    return artifact_uri
