"""INT8 QDQ with power-of-two scales: the rounding, the biases, the accuracy on a plain conv net."""

from __future__ import annotations

import numpy as np
import onnxruntime as ort
import torch
from torch import nn

from ml.export.parts import export_onnx
from ml.export.quantize import check_pow2, quantize_pow2, scales_of


def test_pow2_int8_of_a_small_conv_net_stays_close_to_fp32(tmp_path):
    torch.manual_seed(0)
    net = nn.Sequential(nn.Conv2d(3, 16, 3, padding=1), nn.ReLU(), nn.Conv2d(16, 16, 3, stride=2, padding=1),
                        nn.ReLU(), nn.Conv2d(16, 8, 1)).eval()
    with torch.no_grad():
        for m in net:
            if isinstance(m, nn.Conv2d):
                m.bias.uniform_(-0.5, 0.5)  # biases that matter: their re-quantization is checked
    fp32 = export_onnx(net, torch.zeros(1, 3, 16, 16), tmp_path / "n.onnx", opset=17, input_name="x",
                       output_names=["y"])
    rng = np.random.default_rng(0)
    data = [rng.random((1, 3, 16, 16), dtype=np.float32) for _ in range(8)]
    int8 = tmp_path / "n.int8.onnx"
    assert quantize_pow2(fp32, int8, "x", data) == "minmax"
    assert check_pow2(int8) == []
    fix = scales_of(int8)
    assert fix and all(isinstance(v, int) for v in fix.values())
    x = rng.random((1, 3, 16, 16), dtype=np.float32)
    want = ort.InferenceSession(str(fp32), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    got = ort.InferenceSession(str(int8), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    rel = np.linalg.norm(got - want) / np.linalg.norm(want)
    assert rel < 0.05, rel


def test_a_histogram_calibration_that_cannot_bin_falls_back_to_minmax(tmp_path, monkeypatch):
    """An untrained model's constant tensor makes numpy's histogram fail inside onnxruntime's
    percentile calibrator (seen in tests/flows/test_export_fpga.py); MinMax is used then."""
    import ml.export.quantize as q

    real, calls = q._quantize_static, []

    def flaky(fp32_path, int8_path, input_name, batches, method):
        calls.append(method)
        if method == "percentile":
            raise ValueError("Too many bins for data range. Cannot create 2048 finite-sized bins.")
        real(fp32_path, int8_path, input_name, batches, method)

    monkeypatch.setattr(q, "_quantize_static", flaky)
    net = nn.Sequential(nn.Conv2d(3, 4, 1), nn.ReLU()).eval()
    fp32 = export_onnx(net, torch.zeros(1, 3, 8, 8), tmp_path / "c.onnx", opset=17, input_name="x",
                       output_names=["y"])
    data = [np.random.default_rng(i).random((1, 3, 8, 8), dtype=np.float32) for i in range(3)]
    assert quantize_pow2(fp32, tmp_path / "c.int8.onnx", "x", data, method="percentile") == "minmax"
    assert calls == ["percentile", "minmax"] and check_pow2(tmp_path / "c.int8.onnx") == []
