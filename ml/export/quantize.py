"""INT8 for the DPU: static QDQ quantization with power-of-two, symmetric, per-tensor scales.

onnxruntime's ``quantize_static`` does the calibration and inserts the QuantizeLinear /
DequantizeLinear pairs (QDQ format, int8 activations and weights, symmetric, per tensor, weights
kept as float behind their own Q/DQ pair so that their scale can change). Then:

* :func:`fuse_activations` drops the Q/DQ pair between a convolution and its Relu / Clip
  (ReLU6): the DPU quantizes only the activation's output;
* every scale becomes a power of two, as the DPU needs ("The quantization for DPU uses power-of-2
  scales, symmetry, per-tensor quantizers", UG1414). An activation's calibrated scale goes to the
  nearest power of two (in log2); a weight's to the power of two whose int8 grid reproduces the
  weights with the least squared error (Vitis AI's ``MinMSE``), which may clip a few outlier
  weights. Depthwise convolutions (EfficientNet-Lite, MobileNet) have per-tensor scales over
  channels whose weights differ by orders of magnitude: rounding every scale up (Vitis AI's
  ``NonOverflow``, this module's rule until 2026-12-18) cost the default detector 4.6 and 6.0
  mAP50 points on the simulated cell and ETH-80 (``benchmarks.export_speed``, docs/fpga.md).

The int32 biases are re-quantized with their new scale ``s_input * s_weight``. The result: each
tensor's scale is ``2 ** -fix_pos`` with an integer ``fix_pos`` (Xilinx's "fix point"), listed by
:func:`scales_of`.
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


INT8_RANGE = (-128, 127)
WEIGHT_SCALE_HALVINGS = 3  # how far below the rounded-up scale the weights' MSE search goes


def _pow2_up(scale: np.ndarray) -> np.ndarray:
    return np.exp2(np.ceil(np.log2(scale))).astype(scale.dtype)


def _pow2_nearest(scale: np.ndarray) -> np.ndarray:
    return np.exp2(np.round(np.log2(scale))).astype(scale.dtype)


def pow2_weight_scale(weights: np.ndarray, scale: np.ndarray) -> np.ndarray:
    """The power-of-two scale whose int8 grid gives ``weights`` the least squared error: ``scale``
    rounded up, or one of the ``WEIGHT_SCALE_HALVINGS`` halvings below that."""
    w = weights.astype(np.float64)
    top = float(_pow2_up(scale).reshape(-1)[0])
    if not np.any(w):
        return _pow2_up(scale)

    def error(s: float) -> float:
        return float(np.mean((w - np.clip(np.round(w / s), *INT8_RANGE) * s) ** 2))

    best = min((top / 2 ** k for k in range(WEIGHT_SCALE_HALVINGS + 1)), key=error)
    return np.full_like(scale, best)


def _producers(graph: onnx.GraphProto) -> dict[str, onnx.NodeProto]:
    return {out: node for node in graph.node for out in node.output}


def round_scales_to_pow2(model: onnx.ModelProto) -> onnx.ModelProto:
    """Make every Q/DQ scale of ``model`` a power of two (activations the nearest, weights by
    least squared error) and re-quantize the int32 biases."""
    graph = model.graph
    inits = {t.name: t for t in graph.initializer}
    qdq = [n for n in graph.node if n.op_type in ("QuantizeLinear", "DequantizeLinear")]
    weight_of_scale = {n.input[1]: numpy_helper.to_array(inits[n.input[0]]) for n in qdq
                       if n.op_type == "QuantizeLinear" and n.input[0] in inits
                       and inits[n.input[0]].data_type == onnx.TensorProto.FLOAT}
    new_scales: dict[str, np.ndarray] = {}
    bias_dq = {n.output[0]: n for n in qdq if n.op_type == "DequantizeLinear" and n.input[0] in inits
               and inits[n.input[0]].data_type == onnx.TensorProto.INT32}
    old = {n.input[1]: numpy_helper.to_array(inits[n.input[1]]).astype(np.float64) for n in bias_dq.values()}
    for node in qdq:
        name = node.input[1]
        if node.output[0] in bias_dq or name not in inits:
            continue
        if name not in new_scales:  # a weight's Q and DQ share one scale: decide it once
            value = numpy_helper.to_array(inits[name])
            new_scales[name] = (pow2_weight_scale(weight_of_scale[name], value)
                                if name in weight_of_scale else _pow2_nearest(value))
            inits[name].CopyFrom(numpy_helper.from_array(new_scales[name], name))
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


def fuse_activations(model: onnx.ModelProto) -> onnx.ModelProto:
    """Drop the Q/DQ pair between a Conv and the Relu or Clip (ReLU6) that alone reads it.

    The DPU computes convolution, bias and activation in one step and quantizes only the
    activation's output, as Vitis AI's quantizer places its fix points. onnxruntime's QDQ
    quantizer also quantizes the convolution's output, a symmetric int8 grid half of whose
    values the activation then throws away.
    """
    graph = model.graph
    readers: dict[str, list[onnx.NodeProto]] = {}
    for node in graph.node:
        for name in node.input:
            readers.setdefault(name, []).append(node)
    producers = _producers(graph)
    drop: list[onnx.NodeProto] = []
    for q in [n for n in graph.node if n.op_type == "QuantizeLinear"]:
        source = producers.get(q.input[0])
        if source is None or source.op_type != "Conv" or len(readers.get(q.input[0], [])) != 1:
            continue
        dqs = readers.get(q.output[0], [])
        if len(dqs) != 1 or dqs[0].op_type != "DequantizeLinear":
            continue
        acts = readers.get(dqs[0].output[0], [])
        if len(acts) != 1 or acts[0].op_type not in ("Relu", "Clip"):
            continue
        acts[0].input[0] = q.input[0]
        drop += [q, dqs[0]]
    for node in drop:
        graph.node.remove(node)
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
    model = round_scales_to_pow2(fuse_activations(onnx.load(str(int8_path))))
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
