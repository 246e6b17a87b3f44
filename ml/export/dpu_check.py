"""Does an ONNX part fit a Xilinx DPU? Every node is checked against an allowlist and the limits.

Target: **DPUCZDX8G_ISA1_B4096** (ZCU102 / ZCU104), the edge DPU of the Zynq UltraScale+ boards.
Sources (the numbers below are copied from them):

* UG1414 v3.0 (Vitis AI User Guide), Table 1 "Currently Supported Operators", column
  DPUCZDX8G_ISA1_B4096: ``channel_parallel`` 16, ``bank_depth`` 2048; conv2d kernel w, h in
  [1, 16], strides w, h in [1, 8], ``kernel_w * kernel_h * ceil(input_channel /
  channel_parallel) <= bank_depth``, ``output_channel <= 256 * channel_parallel``; padding at
  most ``kernel - 1`` per side; "If the operation configurations exceed these limitations, the
  operator will be assigned to the CPU".
* PG338 v3.4 (DPUCZDX8G Product Guide), "Features": convolution, depthwise convolution, max
  pooling, average pooling, ReLU / ReLU6 / Leaky ReLU, elementwise-sum and elementwise-multiply,
  concat and batch normalization "supported by tool-chain" (folded into the convolution). Max
  pooling kernel in [1, 8].
* PG389 v1.2 (DPUCVDX8G) and PG403 v1.0: Hard Sigmoid and Hard Swish as DPU activations (used by
  MobileNetV3; on DPUCZDX8G they need Vitis AI >= 2.5 - compile with ``vai_c`` to confirm).
* UG1414: resize / upsample in *nearest* mode; QuantizeLinear / DequantizeLinear pairs are the
  quantizer's fix points (vai_q_onnx writes the same QDQ format).

Not allowed, as the paper found with DNNDK (Sect. 4): Dropout, Flatten/Reshape + Gemm/MatMul (a
fully connected layer on flattened features), non-4-D or dynamic shapes, shape arithmetic
(Shape, Gather, ...), an unfolded BatchNormalization.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from pathlib import Path

import onnx
from onnx import numpy_helper

TARGET = "DPUCZDX8G_ISA1_B4096"
CHANNEL_PARALLEL, BANK_DEPTH = 16, 2048
CONV_KERNEL, CONV_STRIDE, POOL_KERNEL, POOL_STRIDE = (1, 16), (1, 8), (1, 8), (1, 8)

ALLOWED_OPS: dict[str, str] = {
    "Conv": "UG1414 3.0 Table 1 conv2d / depthwise-conv2d",
    "Relu": "PG338 3.4 Features: ReLU",
    "LeakyRelu": "PG338 3.4 Features: Leaky ReLU",
    "Clip": "PG338 3.4 Features: ReLU6 (Clip 0..6 only)",
    "HardSigmoid": "PG389 1.2 / PG403 1.0: Hard Sigmoid",
    "HardSwish": "PG389 1.2 / PG403 1.0: Hard Swish",
    "MaxPool": "PG338 3.4 Features: max pooling",
    "AveragePool": "PG338 3.4 Features: average pooling",
    "GlobalAveragePool": "PG338 3.4 Features: average pooling",
    "Add": "PG338 3.4 Features: elementwise-sum",
    "Mul": "PG338 3.4 Features: elementwise-multiply",
    "Concat": "PG338 3.4 Features: concat",
    "Resize": "UG1414 3.0 Table 1: resize / upsample (nearest only)",
    "QuantizeLinear": "UG1414: quantizer fix point (float2fix)",
    "DequantizeLinear": "UG1414: quantizer fix point (fix2float)",
}
WHY_NOT: dict[str, str] = {
    "Dropout": "Dropout is not supported (paper Sect. 4, DNNDK)",
    "Gemm": "fully connected layer on flattened features (Gemm on Flatten): use the conv head",
    "MatMul": "fully connected layer on flattened features (MatMul): use the conv head",
    "Flatten": "Flatten leaves the 4-D NCHW layout the DPU needs",
    "Reshape": "Reshape leaves the 4-D NCHW layout the DPU needs",
    "BatchNormalization": "BatchNormalization not folded into a Conv",
    "Shape": "shape arithmetic: the graph is not static",
}


@dataclass(frozen=True)
class Violation:
    node: str
    op: str
    rule: str

    def as_dict(self) -> dict[str, str]:
        return {"node": self.node, "op": self.op, "rule": self.rule}


def _attrs(node: onnx.NodeProto) -> dict:
    return {a.name: onnx.helper.get_attribute_value(a) for a in node.attribute}


def _in_range(values, bounds: tuple[int, int]) -> bool:
    return all(bounds[0] <= int(v) <= bounds[1] for v in values)


def _check_conv(node: onnx.NodeProto, weights: dict) -> list[str]:
    a = _attrs(node)
    w = weights.get(node.input[1])  # an INT8 part's weight is followed through its Q/DQ pair
    if w is None:
        return ["conv weight is not a constant"]
    cout, cin_per_group, kh, kw = w.shape
    cin = cin_per_group * int(a.get("group", 1))
    problems = []
    if not _in_range((kh, kw), CONV_KERNEL):
        problems.append(f"kernel {kh}x{kw} outside {CONV_KERNEL}")
    if not _in_range(a.get("strides", (1, 1)), CONV_STRIDE):
        problems.append(f"stride {list(a.get('strides'))} outside {CONV_STRIDE}")
    pads = a.get("pads", (0, 0, 0, 0))
    if any(p > k - 1 for p, k in zip(pads, (kh, kw, kh, kw), strict=True)):
        problems.append(f"padding {list(pads)} exceeds kernel - 1")
    in_size = kh * kw * math.ceil(cin / CHANNEL_PARALLEL)
    if in_size > BANK_DEPTH:
        problems.append(f"in size {kh}*{kw}*ceil({cin}/{CHANNEL_PARALLEL}) = {in_size} > {BANK_DEPTH}")
    if cout > 256 * CHANNEL_PARALLEL:
        problems.append(f"output channels {cout} > {256 * CHANNEL_PARALLEL}")
    return problems


def _check_node(node: onnx.NodeProto, weights: dict) -> list[str]:
    if node.op_type not in ALLOWED_OPS:
        return [WHY_NOT.get(node.op_type, f"{node.op_type} is not a DPU operator")]
    a = _attrs(node)
    if node.op_type == "Conv":
        return _check_conv(node, weights)
    if node.op_type in ("MaxPool", "AveragePool"):
        problems = []
        if not _in_range(a.get("kernel_shape", ()), POOL_KERNEL):
            problems.append(f"pool kernel {list(a.get('kernel_shape'))} outside {POOL_KERNEL}")
        if not _in_range(a.get("strides", (1, 1)), POOL_STRIDE):
            problems.append(f"pool stride {list(a.get('strides'))} outside {POOL_STRIDE}")
        return problems
    if node.op_type == "Resize" and a.get("mode", b"nearest") not in (b"nearest", "nearest"):
        return [f"Resize mode {a.get('mode')!r}: only nearest"]
    if node.op_type == "Clip":
        bounds = [float(weights[n]) if n in weights else None for n in node.input[1:3]]
        if bounds != [0.0, 6.0]:
            return [f"Clip {bounds} is not ReLU6"]
    return []


def _static_4d(value: onnx.ValueInfoProto) -> str | None:
    dims = value.type.tensor_type.shape.dim
    if any(not d.HasField("dim_value") or d.dim_value <= 0 for d in dims):
        return f"'{value.name}' has a dynamic shape"
    if len(dims) != 4:
        return f"'{value.name}' is {len(dims)}-D, the DPU needs 4-D NCHW"
    return None


def check_model(path: str | Path) -> dict:
    """The checker report of the ONNX file ``path``.

    Returns ``{"file", "target", "passed", "nodes", "op_counts", "violations": [{"node", "op",
    "rule"}], "sources"}``; ``passed`` is True when there is no violation.
    """
    model = onnx.load(str(path))
    graph = model.graph
    weights = {t.name: numpy_helper.to_array(t) for t in graph.initializer}
    weights.update({n.output[0]: numpy_helper.to_array(_attrs(n)["value"])
                    for n in graph.node if n.op_type == "Constant" and "value" in _attrs(n)})
    for node in graph.node:  # QDQ: the dequantized weight has the float weight's shape
        if node.op_type in ("QuantizeLinear", "DequantizeLinear") and node.input[0] in weights:
            weights.setdefault(node.output[0], weights[node.input[0]])
    for node in graph.node:
        if node.op_type == "DequantizeLinear" and node.input[0] in weights:
            weights.setdefault(node.output[0], weights[node.input[0]])
    violations = []
    for value in [*graph.input, *graph.output]:
        if value.name not in weights and (problem := _static_4d(value)):
            violations.append(Violation(value.name, "graph input/output", problem))
    counts: dict[str, int] = {}
    for i, node in enumerate(graph.node):
        counts[node.op_type] = counts.get(node.op_type, 0) + 1
        if node.op_type == "Constant":
            continue
        for rule in _check_node(node, weights):
            violations.append(Violation(node.name or f"node{i}", node.op_type, rule))
    return {
        "file": Path(path).name,
        "target": TARGET,
        "passed": not violations,
        "nodes": len(graph.node),
        "op_counts": dict(sorted(counts.items())),
        "violations": [v.as_dict() for v in violations],
        "sources": {op: ALLOWED_OPS[op] for op in sorted(counts) if op in ALLOWED_OPS},
    }


def describe(report: dict) -> str:
    """One line per violation (or 'clean'), for logs and the CLI."""
    if report["passed"]:
        return f"{report['file']}: clean ({report['nodes']} nodes, {TARGET})"
    lines = [f"{report['file']}: {len(report['violations'])} DPU violation(s)"]
    lines += [f"  {v['node']} ({v['op']}): {v['rule']}" for v in report["violations"]]
    return "\n".join(lines)
