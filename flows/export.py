"""The ``export-fpga`` flow: a detector as an FPGA bundle (DPU parts in ONNX FP32 + INT8, manifest,
DPU checker report), calibrated on the current data version and attached to its MLflow version.

Run by ``objreg export --model REF --out DIR``; the learn-object flow calls the task itself after
a promotion when ``export.enabled`` is set.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from prefect import flow
from prefect.artifacts import create_markdown_artifact

from ml.dataset.versioning import DataRepo
from ml.registry import resolve_checkpoint
from ml.tracking import connect
from ml.workspace import Workspace
from tasks.export import export_fpga_bundle
from tasks.versioning import recover_data


def default_out_dir(ws: Workspace, model_name: str, version: str | None) -> Path:
    return ws.state_dir / "exports" / (f"{model_name}-v{version}" if version else "checkpoint")


def _markdown(info: dict[str, Any]) -> str:
    m = info["fp32_match"]
    check = "clean" if info["dpu_passed"] else f"{info['dpu_violations']} violations"
    report = "\n".join(info["dpu_report"])
    return f"""# FPGA export

| | |
|---|---|
| bundle | `{info['bundle']}` |
| model version | {info['model_version']} |
| data version | `{info['data_version']}` |
| DPU check | {check} |
| FP32 edge vs torch | {m['matched']}/{m['n_reference']} detections matched |
| MLflow | `{info['artifact_uri']}` |

```
{report}
```
"""


@flow(name="export-fpga", flow_run_name="export-fpga-{ref}", log_prints=True)
def export_fpga(workspace: str, ref: str = "champion", out_dir: str | None = None) -> dict[str, Any]:
    """Export the model ``ref`` (alias, version or checkpoint path) into ``out_dir``.

    Returns the task's dict (bundle folder, DPU check, FP32 match, MLflow artifact URI).
    """
    ws = Workspace(Path(workspace))
    params = ws.load_params()
    recover_data(ws, params.workspace)
    repo = DataRepo(ws, params.workspace)
    uri = ws.mlflow_tracking_uri(params)
    name = params.detector_model
    weights, registered = resolve_checkpoint(ref, ws, connect(uri), name)
    version = registered.version if registered else None
    out = Path(out_dir).expanduser().resolve() if out_dir else default_out_dir(ws, name, version)
    info = export_fpga_bundle(uri, name, version, out, params.export, repo.manifest(), ws.data_dir,
                              repo.current_version() or "",
                              checkpoint=None if registered else weights)
    create_markdown_artifact(key="export-fpga", markdown=_markdown(info), description="FPGA export")
    print("\n".join(info["dpu_report"]))
    return info
