"""``export-fpga`` on a registered tiny model: the bundle, its MLflow attachment, detect --bundle."""

from __future__ import annotations

import json
import tempfile
from pathlib import Path

import pytest
import yaml

from flows.export import export_fpga
from ml.detector import build_detector, save_checkpoint
from ml.registry import WEIGHTS_FILE
from ml.tracking import CHAMPION, connect, get_version, register_checkpoint, set_alias
from ml.workspace import Workspace
from tests.flows.app.test_cli import objreg

pytestmark = pytest.mark.slow


# Above every detection's feature norm: the untrained model's detections are all "unknown"
RULE = {"threshold": 1e9, "quantile": 0.05, "true_positives": 1, "fitted_on": "test"}


def _register_untrained(ws: Workspace) -> str:
    """Register an untrained tiny detector as champion (export needs weights, not accuracy),
    with an unknown-object rule that calls everything unknown."""
    params = ws.load_params()
    client = connect(ws.mlflow_tracking_uri(params))
    experiment = client.create_experiment("export-test", artifact_location=str(ws.root / "mlartifacts" / "x"))
    run_id = client.create_run(experiment).info.run_id
    model = build_detector(["apple", "lime"], params.model)
    model.unknown_rejection = RULE
    with tempfile.TemporaryDirectory() as folder:
        save_checkpoint(model, Path(folder) / WEIGHTS_FILE, extra={"run_id": run_id})
        version = register_checkpoint(client, run_id, params.detector_model, Path(folder), {})
    set_alias(client, params.detector_model, CHAMPION, version.version)
    return version.version


def test_export_attaches_the_bundle_and_detect_runs_it(workspace, tmp_path):
    raw = yaml.safe_load((workspace / "params.yaml").read_text())
    raw["export"] = {"num_rois": 25, "calibration_images": 2, "int8_fine_tune_steps": 2}
    (workspace / "params.yaml").write_text(yaml.safe_dump(raw))
    ws = Workspace(workspace)
    version = _register_untrained(ws)

    info = export_fpga(str(workspace), CHAMPION, str(tmp_path / "bundle"))
    bundle = Path(info["bundle"])
    manifest = json.loads((bundle / "manifest.json").read_text())
    assert info["model_version"] == version and manifest["model"]["version"] == version
    assert manifest["data_version"] == info["data_version"] != ""
    assert info["dpu_passed"] and all(line.endswith("DPUCZDX8G_ISA1_B4096)") for line in info["dpu_report"])
    assert info["fp32_match"]["n_reference"] == info["fp32_match"]["n_candidate"]

    params = ws.load_params()
    client = connect(ws.mlflow_tracking_uri(params))
    tags = get_version(client, params.detector_model, version).tags
    assert tags["fpga_bundle"] == info["artifact_uri"] and tags["fpga_dpu_check"] == "clean"
    run_id = get_version(client, params.detector_model, version).run_id
    listed = {Path(a.path).name for a in client.list_artifacts(run_id, f"fpga/v{version}")}
    assert {"manifest.json", "dpu_report.json", "backbone_rpn.int8.onnx", "box_head.fp32.onnx"} <= listed

    out = tmp_path / "dets.json"
    done = objreg("detect", str(ws.data_dir / "images"), "--bundle", str(bundle), "--out", str(out),
                  "--score-threshold", "0", cwd=workspace)
    assert done.returncode == 0, done.stderr
    assert "bundle int8" in done.stdout and "not checked at INT8" not in done.stdout
    assert {d["category_name"] for d in json.loads(out.read_text())} == {"unknown"}  # fine-tuned INT8
    assert manifest["unknown_rejection"] == RULE
    # the rule calls every detection unknown, in torch and on the edge alike; drop leaves none
    # (both sources share the code that applies the mode: drop is run once)
    fp32 = ("--bundle", str(bundle), "--precision", "fp32")
    for source, mode, category in ((fp32, "report", {"unknown"}), ((), "report", {"unknown"}),
                                   ((), "drop", set())):
        done = objreg("detect", str(ws.data_dir / "images"), *source, "--out", str(out),
                      "--score-threshold", "0", "--unknown", mode, cwd=workspace)
        assert done.returncode == 0, done.stderr
        found = json.loads(out.read_text())
        assert {d["category_name"] for d in found} == category, (source, mode)
        assert mode != "report" or (found and all(d["known_as"] in ("apple", "lime") for d in found))
    refused = objreg("detect", str(ws.data_dir / "images"), "--out", str(out), "--unknown", "hide",
                     cwd=workspace)
    assert refused.returncode != 0 and "report, drop or off" in refused.stderr
    with pytest.raises(Exception, match="has no version 99"):
        export_fpga(str(workspace), "99", str(tmp_path / "none"))
