"""Box heads, predictors and the RoI heads that expose the box features F(x).

``head: conv`` is the paper's FPGA-compatible head (Fig. 2; DNNDK takes neither Flatten+Dense nor
Dropout): RoIAlign output ``[N, C, k, k]`` -> ``Conv(k x k, no padding)`` (== fc6) -> ReLU ->
``Conv 1x1`` (== fc7) -> ReLU -> two 1x1 conv predictors (class logits; box deltas). Everything
stays 4-D ``[N, *, 1, 1]`` up to the predictors' outputs; the only reshape is the final
``torch.flatten`` of the ``[N, K, 1, 1]`` logits / deltas to ``[N, K]``, which is a view and is
done on the host after the DPU part. Softmax is applied at inference by torchvision's
``postprocess_detections`` as usual.

``head: mlp`` is torchvision's ``TwoMLPHead`` + a ``FastRCNNPredictor`` (:class:`LinearPredictor`).

Both predictors name their layers ``cls_score`` and ``bbox_pred`` (torchvision's names and state
dict keys), so :func:`ml.detector.model.add_class` grows either kind the same way. Those layers
are :class:`GroupedLinear` / :class:`GroupedConv1x1`: one weight tensor, but the output rows are
computed in *row groups* (one group per ``add_class`` call). A GEMM's summation order depends on
its output size (on this CPU a Linear with 3 vs 4 outputs already differs in the last bit), so
computing the old rows as their own group, with the very shapes they had before, is what makes
old-class logits bit-identical after a class is added, on any device. With one group (every
freshly built model) the forward is the plain ``nn.Linear`` / ``nn.Conv2d`` one; an exporter may
always use the single fused weight.

:class:`ObjregRoIHeads` is torchvision's ``RoIHeads`` for boxes only, with two seams:

* :meth:`ObjregRoIHeads.box_loss` computes the box-branch loss (default: torchvision's
  ``fastrcnn_loss``) and receives the box features F(x) (the predictor's input, ``[N, D]``): an
  open-set loss (entropic / objectosphere) subclasses and overrides it.
* after every forward, ``last_features`` / ``last_class_logits`` / ``last_box_regression`` /
  ``last_labels`` (training only) hold the latest per-proposal values, detached. With
  ``return_features = True`` the eval output of each image also carries ``features`` ``[D]`` per
  detection (and ``proposal_index``), e.g. for a t-SNE plot of detections.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchvision.models.detection.faster_rcnn import TwoMLPHead
from torchvision.models.detection.roi_heads import RoIHeads, fastrcnn_loss
from torchvision.ops import boxes as box_ops

HEADS: tuple[str, ...] = ("conv", "mlp")


def exporting() -> bool:
    """True while ONNX export, tracing, scripting or ``torch.export`` runs the model."""
    is_exporting = getattr(torch.compiler, "is_exporting", lambda: False)
    return (
        torch.onnx.is_in_onnx_export()
        or torch.jit.is_tracing()
        or torch.jit.is_scripting()
        or is_exporting()
    )


class ConvBoxHead(nn.Module):
    """fc6/fc7 as convolutions: ``[N, C, k, k] -> [N, channels, 1, 1]`` (no Linear, no Dropout).

    A ``k x k`` convolution without padding on a ``k x k`` input *is* one matrix product, and on
    a CPU oneDNN runs this shape about 6x slower than the GEMM (0.82 s vs 0.14 s forward +
    backward for 256 RoIs, 256 channels, k = 7, one core). So outside export, with
    ``use_gemm`` (default), fc6 is computed as ``linear(x.flatten(1), fc6.weight.flatten(1))``:
    the same function of the same ``fc6`` Conv2d weights (equal up to float rounding). ONNX
    export, tracing and ``torch.export`` always run the convolution itself, so the exported
    graph holds a Conv node for the DPU.
    """

    def __init__(self, in_channels: int, roi_size: int, channels: int) -> None:
        super().__init__()
        self.fc6 = nn.Conv2d(in_channels, channels, kernel_size=roi_size, padding=0)
        self.fc7 = nn.Conv2d(channels, channels, kernel_size=1)
        self.out_channels = channels
        self.use_gemm = True

    def forward(self, x: Tensor) -> Tensor:
        if self.use_gemm and not exporting() and tuple(x.shape[-2:]) == self.fc6.kernel_size:
            weight = self.fc6.weight.flatten(1)
            x = F.linear(x.flatten(1), weight, self.fc6.bias)[:, :, None, None]
        else:
            x = self.fc6(x)
        return F.relu(self.fc7(F.relu(x)))


class GroupedLinear(nn.Linear):
    """``nn.Linear`` whose output rows are computed in ``row_groups`` (see the module docstring)."""

    def __init__(self, in_features: int, out_features: int) -> None:
        super().__init__(in_features, out_features)
        self.row_groups: tuple[int, ...] = (out_features,)

    def forward(self, x: Tensor) -> Tensor:
        if len(self.row_groups) == 1:
            return super().forward(x)
        parts = zip(
            self.weight.split(self.row_groups), self.bias.split(self.row_groups), strict=True
        )
        return torch.cat([F.linear(x, w, b) for w, b in parts], dim=-1)


class GroupedConv1x1(nn.Conv2d):
    """1x1 ``nn.Conv2d`` whose output channels are computed in ``row_groups``."""

    def __init__(self, in_channels: int, out_channels: int) -> None:
        super().__init__(in_channels, out_channels, kernel_size=1)
        self.row_groups: tuple[int, ...] = (out_channels,)

    def forward(self, x: Tensor) -> Tensor:
        if len(self.row_groups) == 1:
            return super().forward(x)
        parts = zip(
            self.weight.split(self.row_groups), self.bias.split(self.row_groups), strict=True
        )
        return torch.cat([F.conv2d(x, w, b) for w, b in parts], dim=1)


def grouped_like(layer: nn.Module, out_rows: int) -> GroupedLinear | GroupedConv1x1:
    """A new grouped layer of ``layer``'s kind and input size with ``out_rows`` outputs."""
    if isinstance(layer, GroupedLinear):
        return GroupedLinear(layer.in_features, out_rows)
    if isinstance(layer, GroupedConv1x1):
        return GroupedConv1x1(layer.in_channels, out_rows)
    raise TypeError(f"not a grouped predictor layer: {type(layer).__name__}")


class ConvPredictor(nn.Module):
    """1x1 conv class logits and box deltas; ``[N, D, 1, 1] -> ([N, K], [N, 4K])``.

    ``num_classes`` counts the background (label 0) like torchvision's ``FastRCNNPredictor``.
    """

    def __init__(self, in_channels: int, num_classes: int) -> None:
        super().__init__()
        self.cls_score = GroupedConv1x1(in_channels, num_classes)
        self.bbox_pred = GroupedConv1x1(in_channels, num_classes * 4)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        if x.dim() != 4:
            raise ValueError(f"ConvPredictor expects [N, C, 1, 1] features, got {tuple(x.shape)}")
        # The flatten of [N, K, 1, 1] is the only reshape; it runs after the DPU part.
        return torch.flatten(self.cls_score(x), 1), torch.flatten(self.bbox_pred(x), 1)


class LinearPredictor(nn.Module):
    """torchvision's ``FastRCNNPredictor`` (same layers, keys and forward) with grouped rows."""

    def __init__(self, in_channels: int, num_classes: int) -> None:
        super().__init__()
        self.cls_score = GroupedLinear(in_channels, num_classes)
        self.bbox_pred = GroupedLinear(in_channels, num_classes * 4)

    def forward(self, x: Tensor) -> tuple[Tensor, Tensor]:
        if x.dim() == 4 and list(x.shape[2:]) != [1, 1]:
            raise ValueError(f"x has the wrong shape, expecting the last two dimensions to be [1,1] "
                             f"instead of {list(x.shape[2:])}")
        x = x.flatten(start_dim=1)
        return self.cls_score(x), self.bbox_pred(x)


def build_box_head(
    kind: str, in_channels: int, roi_size: int, channels: int, num_classes: int
) -> tuple[nn.Module, nn.Module]:
    """``(box_head, box_predictor)`` for ``kind`` in :data:`HEADS`; num_classes incl. background."""
    if kind == "conv":
        return ConvBoxHead(in_channels, roi_size, channels), ConvPredictor(channels, num_classes)
    if kind == "mlp":
        head = TwoMLPHead(in_channels * roi_size * roi_size, channels)
        return head, LinearPredictor(channels, num_classes)
    raise ValueError(f"unknown head '{kind}' (known: {', '.join(HEADS)})")


class ObjregRoIHeads(RoIHeads):
    """torchvision's ``RoIHeads`` (boxes only) with a replaceable loss and exposed features F(x)."""

    #: when True, eval results carry ``features`` (F(x) per detection) and ``proposal_index``
    return_features: bool = False
    #: after the per-class NMS, drop detections overlapping a higher-scoring one of any class
    #: by this IoU (``model.box_one_name_iou``); None: torchvision's output
    one_name_iou: float | None = None

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.last_features: Tensor | None = None
        self.last_class_logits: Tensor | None = None
        self.last_box_regression: Tensor | None = None
        self.last_labels: Tensor | None = None

    def box_loss(
        self,
        class_logits: Tensor,
        box_regression: Tensor,
        labels: list[Tensor],
        regression_targets: list[Tensor],
        features: Tensor,
    ) -> dict[str, Tensor]:
        """The box branch's losses. Override for another loss.

        Args:
            class_logits: ``[N, K]`` for the N sampled proposals of the whole batch.
            box_regression: ``[N, 4K]``.
            labels: per image, ``[n_i]`` int64 sampled labels (0 = background), sum n_i = N.
            regression_targets: per image, ``[n_i, 4]``.
            features: F(x), ``[N, D]``, the predictor's input, still attached to the graph.

        Returns:
            A dict of scalar losses; the trainer sums all values of the model's loss dict.
        """
        del features  # the closed-set loss does not use F(x)
        loss_classifier, loss_box_reg = fastrcnn_loss(
            class_logits, box_regression, labels, regression_targets
        )
        return {"loss_classifier": loss_classifier, "loss_box_reg": loss_box_reg}

    def forward(
        self,
        features: dict[str, Tensor],
        proposals: list[Tensor],
        image_shapes: list[tuple[int, int]],
        targets: list[dict[str, Tensor]] | None = None,
    ) -> tuple[list[dict[str, Tensor]], dict[str, Tensor]]:
        if self.has_mask() or self.has_keypoint():
            raise NotImplementedError("ObjregRoIHeads handles boxes only")
        if targets is not None:
            for t in targets:
                if not t["boxes"].is_floating_point():
                    raise TypeError(f"target boxes must be float, got {t['boxes'].dtype}")
                if t["labels"].dtype != torch.int64:
                    raise TypeError(f"target labels must be int64, got {t['labels'].dtype}")

        labels: list[Tensor] | None = None
        regression_targets: list[Tensor] | None = None
        if self.training:
            if targets is None:
                raise ValueError("targets are required in training mode")
            proposals, _, labels, regression_targets = self.select_training_samples(
                proposals, targets
            )

        pooled = self.box_roi_pool(features, proposals, image_shapes)
        box_features = self.box_head(pooled)
        class_logits, box_regression = self.box_predictor(box_features)
        flat_features = torch.flatten(box_features, 1)
        self.last_features = flat_features.detach()
        self.last_class_logits = class_logits.detach()
        self.last_box_regression = box_regression.detach()

        if self.training:
            assert labels is not None and regression_targets is not None
            self.last_labels = torch.cat(labels).detach()
            losses = self.box_loss(
                class_logits, box_regression, labels, regression_targets, flat_features
            )
            return [], losses

        self.last_labels = None
        boxes, scores, det_labels, index = self.postprocess_with_index(
            class_logits, box_regression, proposals, image_shapes
        )
        result: list[dict[str, Tensor]] = []
        offsets = [0]
        for p in proposals:
            offsets.append(offsets[-1] + p.shape[0])
        for i in range(len(boxes)):
            out = {"boxes": boxes[i], "labels": det_labels[i], "scores": scores[i]}
            if self.return_features:
                out["proposal_index"] = index[i]
                out["features"] = flat_features[offsets[i] + index[i]]
            result.append(out)
        return result, {}

    def postprocess_with_index(
        self,
        class_logits: Tensor,
        box_regression: Tensor,
        proposals: list[Tensor],
        image_shapes: list[tuple[int, int]],
    ) -> tuple[list[Tensor], list[Tensor], list[Tensor], list[Tensor]]:
        """torchvision's ``postprocess_detections``, also returning each detection's proposal index.

        Same operations in the same order (tested against the parent's method), plus an index
        tensor carried through every filtering step.
        """
        device = class_logits.device
        num_classes = class_logits.shape[-1]
        boxes_per_image = [p.shape[0] for p in proposals]
        pred_boxes = self.box_coder.decode(box_regression, proposals)
        pred_scores = F.softmax(class_logits, -1)

        all_boxes, all_scores, all_labels, all_index = [], [], [], []
        for boxes, scores, image_shape in zip(
            pred_boxes.split(boxes_per_image, 0),
            pred_scores.split(boxes_per_image, 0),
            image_shapes,
            strict=True,
        ):
            boxes = box_ops.clip_boxes_to_image(boxes, image_shape)
            n = boxes.shape[0]
            labels = torch.arange(num_classes, device=device).view(1, -1).expand_as(scores)
            index = torch.arange(n, device=device).view(-1, 1).expand_as(scores)
            boxes = boxes[:, 1:].reshape(-1, 4)
            scores = scores[:, 1:].reshape(-1)
            labels = labels[:, 1:].reshape(-1)
            index = index[:, 1:].reshape(-1)

            inds = torch.where(scores > self.score_thresh)[0]
            boxes, scores, labels, index = boxes[inds], scores[inds], labels[inds], index[inds]
            keep = box_ops.remove_small_boxes(boxes, min_size=1e-2)
            boxes, scores, labels, index = boxes[keep], scores[keep], labels[keep], index[keep]
            keep = box_ops.batched_nms(boxes, scores, labels, self.nms_thresh)
            if self.one_name_iou is not None:  # sorted by score, as batched_nms leaves them
                keep = keep[box_ops.nms(boxes[keep], scores[keep], self.one_name_iou)]
            keep = keep[: self.detections_per_img]
            boxes, scores, labels, index = boxes[keep], scores[keep], labels[keep], index[keep]

            all_boxes.append(boxes)
            all_scores.append(scores)
            all_labels.append(labels)
            all_index.append(index)
        return all_boxes, all_scores, all_labels, all_index
