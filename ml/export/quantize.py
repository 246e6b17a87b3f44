"""INT8 for the DPU: static QDQ quantization with power-of-two, symmetric, per-tensor scales.

onnxruntime's ``quantize_static`` does the calibration and inserts the QuantizeLinear /
DequantizeLinear pairs (QDQ format, int8 activations and weights, symmetric, per tensor, weights
kept as float behind their own Q/DQ pair so that their scale can change). Then every scale is
rounded **up** to a power of two, as the DPU needs ("The quantization for DPU uses power-of-2
scales, symmetry, per-tensor quantizers", UG1414): rounding up never clips the calibrated range
(Vitis AI's ``NonOverflow`` method). The int32 biases are re-quantized with their new scale
``s_input * s_weight``. The result: each tensor's scale is ``2 ** -fix_pos`` with an integer
``fix_pos`` (Xilinx's "fix point"), listed by :func:`scales_of`.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Iterator
from pathlib import Path

import numpy as np
import onnx
from onnx import numpy_helper
from onnxruntime.quantization import (
    CalibrationDataReader,
    CalibrationMethod,
    QuantFormat,
    QuantType,
    quantize_static,
)

CALIBRATION = {"minmax": CalibrationMethod.MinMax, "percentile": CalibrationMethod.Percentile,
               "entropy": CalibrationMethod.Entropy}


class _Reader(CalibrationDataReader):
    """Feeds ``{input_name: array}`` for each array of ``batches``."""

    def __init__(self, input_name: str, batches: Iterable[np.ndarray]) -> None:
        self._items: Iterator[np.ndarray] = iter(batches)
        self._name = input_name

    def get_next(self) -> dict[str, np.ndarray] | None:
        item = next(self._items, None)
        return None if item is None else {self._name: item}


def _pow2_up(scale: np.ndarray) -> np.ndarray:
    return np.exp2(np.ceil(np.log2(scale))).astype(scale.dtype)


def _producers(graph: onnx.GraphProto) -> dict[str, onnx.NodeProto]:
    return {out: node for node in graph.node for out in node.output}


def round_scales_to_pow2(model: onnx.ModelProto) -> onnx.ModelProto:
    """Round every Q/DQ scale of ``model`` up to a power of two and re-quantize int32 biases."""
    graph = model.graph
    inits = {t.name: t for t in graph.initializer}
    qdq = [n for n in graph.node if n.op_type in ("QuantizeLinear", "DequantizeLinear")]
    bias_dq = {n.output[0]: n for n in qdq if n.op_type == "DequantizeLinear" and n.input[0] in inits
               and inits[n.input[0]].data_type == onnx.TensorProto.INT32}
    old = {n.input[1]: numpy_helper.to_array(inits[n.input[1]]).astype(np.float64) for n in bias_dq.values()}
    for node in qdq:
        name = node.input[1]
        if node.output[0] in bias_dq or name not in inits:
            continue
        value = numpy_helper.to_array(inits[name])
        inits[name].CopyFrom(numpy_helper.from_array(_pow2_up(value), name))
    producers = _producers(graph)
    for node in graph.node:
        if len(node.input) < 3 or node.input[2] not in bias_dq:
            continue
        dq = bias_dq[node.input[2]]
        inputs = [producers.get(node.input[0]), producers.get(node.input[1])]
        if any(p is None or p.op_type != "DequantizeLinear" for p in inputs):
            continue  # an unquantized input: onnxruntime left this bias alone too
        s_x, s_w = (numpy_helper.to_array(inits[p.input[1]]).astype(np.float64) for p in inputs)
        q = numpy_helper.to_array(inits[dq.input[0]]).astype(np.float64)
        new_scale = np.broadcast_to(s_x * s_w, old[dq.input[1]].shape)  # exact: both powers of two
        requantized = np.clip(np.round(q * old[dq.input[1]] / new_scale), -2**31, 2**31 - 1).astype(np.int32)
        inits[dq.input[0]].CopyFrom(numpy_helper.from_array(requantized, dq.input[0]))
        inits[dq.input[1]].CopyFrom(numpy_helper.from_array(new_scale.astype(np.float32),
                                                            dq.input[1]))
    return model


def quantize_pow2(fp32_path: str | Path, int8_path: str | Path, input_name: str,
                  batches: Iterable[np.ndarray], *, method: str = "minmax") -> str:
    """Calibrate on ``batches`` (arrays of the fixed input shape), quantize, round the scales.

    Returns the calibration method used: a histogram method (percentile, entropy) cannot bin a
    tensor that is constant over the calibration data (numpy: "Too many bins for data range"),
    which happens in untrained models; then MinMax is used instead.
    """
    int8_path = Path(int8_path)
    batches = list(batches)  # a retry reads them again
    try:
        _quantize_static(fp32_path, int8_path, input_name, batches, method)
    except ValueError as err:
        if method == "minmax" or "bins" not in str(err):
            raise
        method = "minmax"
        _quantize_static(fp32_path, int8_path, input_name, batches, method)
    model = round_scales_to_pow2(onnx.load(str(int8_path)))
    onnx.save(model, str(int8_path))
    onnx.checker.check_model(str(int8_path), full_check=True)
    return method


def _quantize_static(fp32_path, int8_path, input_name: str, batches: list[np.ndarray], method: str) -> None:
    quantize_static(
        str(fp32_path), str(int8_path), _Reader(input_name, batches),
        quant_format=QuantFormat.QDQ, per_channel=False,
        activation_type=QuantType.QInt8, weight_type=QuantType.QInt8,
        calibrate_method=CALIBRATION[method],
        extra_options={"ActivationSymmetric": True, "WeightSymmetric": True, "AddQDQPairToWeight": True},
    )


def scales_of(int8_path: str | Path) -> dict[str, int]:
    """``{tensor: fix_pos}`` of every quantized tensor (scale ``2 ** -fix_pos``)."""
    model = onnx.load(str(int8_path))
    inits = {t.name: t for t in model.graph.initializer}
    out: dict[str, int] = {}
    for node in model.graph.node:
        if node.op_type == "QuantizeLinear" and node.input[1] in inits:
            scale = numpy_helper.to_array(inits[node.input[1]])
            out[node.input[0]] = int(round(-math.log2(float(scale.reshape(-1)[0]))))
    return out


def check_pow2(int8_path: str | Path) -> list[str]:
    """Tensors whose scale is not a power of two or whose zero point is not 0 (should be none)."""
    model = onnx.load(str(int8_path))
    inits = {t.name: numpy_helper.to_array(t) for t in model.graph.initializer}
    bad = []
    for node in model.graph.node:
        if node.op_type not in ("QuantizeLinear", "DequantizeLinear"):
            continue
        scale = inits.get(node.input[1])
        zero = inits.get(node.input[2]) if len(node.input) > 2 else None
        if scale is None or not np.all(np.log2(scale) == np.round(np.log2(scale))):
            bad.append(f"{node.name}: scale {scale} is not a power of two")
        elif scale.size != 1 and not (scale == scale.reshape(-1)[0]).all():
            bad.append(f"{node.name}: scale is not per tensor")
        elif zero is not None and np.any(zero != 0):
            bad.append(f"{node.name}: zero point is not 0 (not symmetric)")
    return bad
