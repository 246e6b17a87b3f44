"""INT8 QDQ with power-of-two scales: the rounding, the weights' scales, the biases, the accuracy on a
plain conv net."""

from __future__ import annotations

import numpy as np
import onnx
import onnxruntime as ort
import torch
from torch import nn

from ml.export.parts import export_onnx
from ml.export.quantize import INT8_RANGE, check_pow2, pow2_weight_scale, quantize_pow2, scales_of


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
    graph = onnx.load(str(int8)).graph
    producer = {out: node.op_type for node in graph.node for out in node.output}
    relus = [node for node in graph.node if node.op_type == "Relu"]
    assert len(relus) == 2 and all(producer[r.input[0]] == "Conv" for r in relus)  # one fix point: after it
    x = rng.random((1, 3, 16, 16), dtype=np.float32)
    want = ort.InferenceSession(str(fp32), providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    unfused = ort.SessionOptions()  # the QDQ graph as written, as ml.edge runs INT8 (see there)
    unfused.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    got = ort.InferenceSession(str(int8), unfused, providers=["CPUExecutionProvider"]).run(None, {"x": x})[0]
    rel = np.linalg.norm(got - want) / np.linalg.norm(want)
    assert rel < 0.05, rel


def _int8_error(weights: np.ndarray, scale: float) -> float:
    return float(np.mean((weights - np.clip(np.round(weights / scale), *INT8_RANGE) * scale) ** 2))


def test_a_weights_scale_is_the_power_of_two_with_the_least_int8_error():
    """One outlier weight would stretch a rounded-up scale over the whole tensor; a smaller power
    of two clips the outlier and keeps the other weights' precision."""
    weights = np.random.default_rng(0).normal(0.0, 0.01, 2000).astype(np.float32)
    weights[0] = 1.0
    calibrated = np.asarray(np.abs(weights).max() / 127, np.float32)  # onnxruntime's symmetric scale
    chosen = float(pow2_weight_scale(weights, calibrated))
    rounded_up = 2.0 ** np.ceil(np.log2(calibrated))
    assert np.log2(chosen) == round(np.log2(chosen))  # a power of two
    assert chosen < rounded_up
    assert _int8_error(weights, chosen) < _int8_error(weights, rounded_up)
    for k in range(4):
        assert _int8_error(weights, chosen) <= _int8_error(weights, rounded_up / 2 ** k)


def test_all_zero_weights_keep_the_rounded_up_scale():
    assert float(pow2_weight_scale(np.zeros(8, np.float32), np.asarray(0.3, np.float32))) == 0.5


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
