"""FPGA export: the detector split into DPU parts (ONNX, FP32 + INT8 power-of-two QDQ), the DPU
compatibility checker and the bundle the edge runtime (:mod:`ml.edge`) runs.

Public API::

    export_bundle(model, out_dir, export_params, calibration_images, data_version=, model_info=)
    check_model(onnx_path) -> report dict; describe(report) -> str

The INT8 parts come from a copy of the model fine-tuned onto the DPU's int8 weight grid
(:mod:`ml.export.qat`, ``export.int8_fine_tune_steps``).
"""

from ml.export.bundle import ExportError, export_bundle, input_size
from ml.export.dpu_check import check_model, describe

__all__ = ["ExportError", "check_model", "describe", "export_bundle", "input_size"]
