"""The DPU checker on small ONNX graphs made with torch: what passes, and each rule that fails."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from ml.export.dpu_check import BANK_DEPTH, CHANNEL_PARALLEL, TARGET, check_model, describe
from ml.export.parts import export_onnx


def _export(net: nn.Module, tmp_path, shape=(1, 3, 16, 16)):
    return export_onnx(net.eval(), torch.zeros(*shape), tmp_path / "part.onnx", opset=17,
                       input_name="x", output_names=["y"])


def _rules(report: dict) -> list[str]:
    return [v["rule"] for v in report["violations"]]


def test_a_conv_relu6_pool_net_is_clean(tmp_path):
    net = nn.Sequential(nn.Conv2d(3, 16, 3, padding=1), nn.ReLU6(), nn.MaxPool2d(2),
                        nn.Conv2d(16, 8, 1), nn.ReLU())
    report = check_model(_export(net, tmp_path))
    assert report["passed"], report["violations"]
    assert report["target"] == TARGET
    assert report["op_counts"]["Conv"] == 2 and "Clip" in report["sources"]
    assert describe(report).endswith(f"clean ({report['nodes']} nodes, {TARGET})")


def test_a_fully_connected_head_is_refused_with_the_reason(tmp_path):
    net = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.Flatten(), nn.Linear(4 * 16 * 16, 5))
    report = check_model(_export(net, tmp_path))
    assert not report["passed"]
    ops = {v["op"] for v in report["violations"]}
    assert ops & {"Flatten", "Reshape"} and ops & {"Gemm", "MatMul"}
    assert any("use the conv head" in rule for rule in _rules(report))
    text = describe(report)
    assert f"{len(report['violations'])} DPU violation(s)" in text.splitlines()[0]


@pytest.mark.parametrize(("conv", "rule"), [
    (nn.Conv2d(3, 4, 17, padding=8), "kernel 17x17 outside"),
    (nn.Conv2d(3, 4, 3, stride=9, padding=1), "stride [9, 9] outside"),
])
def test_conv_limits_of_the_target(tmp_path, conv, rule):
    report = check_model(_export(conv, tmp_path, shape=(1, 3, 40, 40)))
    assert any(r.startswith(rule) for r in _rules(report)), _rules(report)


def test_a_conv_whose_input_exceeds_the_bank_depth_is_refused(tmp_path):
    channels = CHANNEL_PARALLEL * (BANK_DEPTH // 9 + 1)  # 3x3 kernels: one channel group too many
    report = check_model(_export(nn.Conv2d(channels, 4, 3, padding=1), tmp_path,
                                 shape=(1, channels, 4, 4)))
    assert any(r.startswith("in size 3*3*ceil(") and r.endswith(f"> {BANK_DEPTH}")
               for r in _rules(report)), _rules(report)


def test_a_clip_that_is_not_relu6_and_a_bilinear_resize_are_refused(tmp_path):
    class Net(nn.Module):
        def forward(self, x):
            x = torch.clamp(x, 0.0, 5.0)
            return nn.functional.interpolate(x, scale_factor=2.0, mode="bilinear")

    rules = _rules(check_model(_export(Net(), tmp_path)))
    assert any(r.startswith("Clip [0.0, 5.0] is not ReLU6") for r in rules), rules
    assert any(r.startswith("Resize mode") and "only nearest" in r for r in rules), rules


def test_a_dynamic_batch_is_refused(tmp_path):
    path = tmp_path / "dynamic.onnx"  # export_onnx always fixes the shape: torch's own exporter
    torch.onnx.export(nn.Conv2d(3, 4, 3, padding=1).eval(), (torch.zeros(1, 3, 8, 8),), str(path),
                      opset_version=17, dynamo=False, input_names=["x"], output_names=["y"],
                      dynamic_axes={"x": {0: "batch"}, "y": {0: "batch"}})
    rules = _rules(check_model(path))
    assert "'x' has a dynamic shape" in rules
