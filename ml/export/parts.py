"""The detector cut into its two DPU parts, and their ONNX export.

* :class:`BackboneRPNPart`: normalised image ``[1, 3, H, W]`` (fixed H, W) -> every feature map
  ``feat_<name>`` ``[1, C, h, w]``, then the RPN head's ``objectness_<i>`` ``[1, A, h, w]`` and
  ``rpn_deltas_<i>`` ``[1, 4A, h, w]`` per map, and on an FPN backbone ``body_top``, the body's
  coarsest map (``[1, C, h, w]``: what the unknown-object rule pools).
* :class:`BoxHeadPart`: pooled RoI features ``[R, C, k, k]`` (fixed R) -> ``class_logits``
  ``[R, K, 1, 1]``, ``box_deltas`` ``[R, 4K, 1, 1]`` and ``box_features`` ``[R, D, 1, 1]`` (F(x),
  the predictor's input, whose norm the unknown-object rule reads) (the ``mlp`` head gives
  ``[R, K]``, ``[R, 4K]``, ``[R, D]`` after a Flatten + Gemm, which the DPU checker reports).

Everything between them (anchors, decoding, NMS, RoIAlign, softmax) is the CPU part in
:mod:`ml.edge`. The export runs torch's TorchScript-based ONNX exporter (``dynamo=False``: the
dynamo exporter needs onnxscript, which is not installed) at a fixed opset, then onnxruntime's
*basic* graph optimisations fold constants (the FPN's Resize sizes become an initializer, so no
Shape op is left) and fold BatchNorm / FrozenBatchNorm into the convolutions; the result is
checked with ``onnx.checker``.
"""

from __future__ import annotations

import tempfile
import warnings
from collections import OrderedDict
from pathlib import Path

import onnx
import onnxruntime as ort
import torch
import torch.nn.functional as F
from torch import Tensor, nn

from ml.detector.features import supports_features
from ml.detector.heads import ConvBoxHead
from ml.detector.model import Detector
from ml.edge.runtime import BODY_TOP


class BackboneRPNPart(nn.Module):
    """Backbone + FPN + RPN head convolutions of ``detector`` (see the module docstring)."""

    def __init__(self, detector: Detector) -> None:
        super().__init__()
        self.backbone = detector.backbone
        self.rpn_head = detector.rpn.head
        self.body_top = supports_features(detector)

    def forward(self, image: Tensor) -> tuple[Tensor, ...]:
        if not self.body_top:
            features = self.backbone(image)
            maps = list(features.values()) if isinstance(features, dict) else [features]
            objectness, deltas = self.rpn_head(maps)
            return (*maps, *objectness, *deltas)
        fpn, body_top = fpn_and_body_top(self.backbone, image)
        maps = list(fpn.values())
        objectness, deltas = self.rpn_head(maps)
        return (*maps, *objectness, *deltas, body_top)


def fpn_and_body_top(backbone: nn.Module, image: Tensor) -> tuple[OrderedDict[str, Tensor], Tensor]:
    """A body + FPN backbone's FPN maps and its body's coarsest map, which the unknown-object rule
    pools (``ml.detector.features.pool_body``)."""
    body = backbone.body(image)
    named = body if isinstance(body, dict) else OrderedDict((str(i), m) for i, m in enumerate(body))
    return backbone.fpn(named), list(named.values())[-1]


class BoxHeadPart(nn.Module):
    """The box head + predictor of ``detector`` on a fixed batch of pooled RoIs.

    The predictor's row groups (:mod:`ml.detector.heads`) only keep old logits bit-identical
    in torch after ``add_class``; here the single fused weight is used.
    """

    def __init__(self, detector: Detector) -> None:
        super().__init__()
        self.box_head = detector.roi_heads.box_head
        predictor = detector.roi_heads.box_predictor
        self.cls_score, self.bbox_pred = predictor.cls_score, predictor.bbox_pred
        self.conv = isinstance(self.box_head, ConvBoxHead)

    def forward(self, pooled: Tensor) -> tuple[Tensor, Tensor, Tensor]:
        x = self.box_head(pooled)
        if self.conv:
            return (F.conv2d(x, self.cls_score.weight, self.cls_score.bias),
                    F.conv2d(x, self.bbox_pred.weight, self.bbox_pred.bias), x)
        x = x.flatten(1)
        return (F.linear(x, self.cls_score.weight, self.cls_score.bias),
                F.linear(x, self.bbox_pred.weight, self.bbox_pred.bias), x)


#: the box head part's outputs, in order
BOX_HEAD_OUTPUTS = ["class_logits", "box_deltas", "box_features"]


def feature_names(detector: Detector, image: Tensor) -> list[str]:
    """The backbone's feature map names in output order (``['0']`` for a single-map body)."""
    with torch.no_grad():
        out = detector.backbone(image)
    return list(out.keys()) if isinstance(out, dict) else ["0"]


def backbone_output_names(names: list[str], body_top: bool = False) -> list[str]:
    """Output names of :class:`BackboneRPNPart` for feature maps ``names`` (``body_top``: the
    part also gives the body's coarsest map, ``BODY_TOP``)."""
    levels = range(len(names))
    return ([f"feat_{n}" for n in names] + [f"objectness_{i}" for i in levels]
            + [f"rpn_deltas_{i}" for i in levels] + ([BODY_TOP] if body_top else []))



def _optimise_basic(src: Path, dst: Path) -> None:
    """onnxruntime's basic (standard-op) graph optimisations of ``src``, written to ``dst``."""
    options = ort.SessionOptions()
    options.graph_optimization_level = ort.GraphOptimizationLevel.ORT_ENABLE_BASIC
    options.optimized_model_filepath = str(dst)
    ort.InferenceSession(str(src), options, providers=["CPUExecutionProvider"])
    model = onnx.load(str(dst))
    used = {n.domain or "" for n in model.graph.node}
    keep = [o for o in model.opset_import if (o.domain or "") in used or o.domain in ("", "ai.onnx")]
    del model.opset_import[:]
    model.opset_import.extend(keep)  # ORT lists its own domains; the graph uses only ai.onnx
    onnx.save(model, str(dst))


def export_onnx(module: nn.Module, example: Tensor, path: Path, *, opset: int, input_name: str,
                output_names: list[str]) -> Path:
    """Export ``module`` at ``example``'s fixed shape to ``path``; optimised and checked."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    module.eval()
    with tempfile.TemporaryDirectory() as tmp, torch.no_grad(), warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice
        raw = Path(tmp) / "raw.onnx"
        torch.onnx.export(module, (example,), str(raw), opset_version=opset, dynamo=False,
                          input_names=[input_name], output_names=output_names,
                          do_constant_folding=True)
        _optimise_basic(raw, path)
    onnx.checker.check_model(str(path), full_check=True)
    return path
