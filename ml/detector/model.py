"""The detector: torchvision's ``FasterRCNN`` assembled from a named backbone and head.

Label mapping: a detector knows ``classes`` (a list of names, in order); label ``i`` (1-based)
is ``classes[i - 1]`` and label 0 is the background. The class list travels with the model
(``model.classes``) and with its checkpoint. New classes are appended (:func:`add_class`), so an
old class keeps its label forever.

Input/output are torchvision's: ``list[Tensor[3, H, W]]`` RGB in 0-1; in training, targets
``boxes`` (float ``[n, 4]`` x1, y1, x2, y2 pixels, may be empty) and ``labels`` (int64 ``[n]``)
and a dict of losses back; in eval a list of ``{"boxes", "labels", "scores"}``.
"""

from __future__ import annotations

import copy
from collections.abc import Sequence

import torch
from torch import nn
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.faster_rcnn import FasterRCNN

from ml.config import ModelParams
from ml.detector.backbones import build_backbone
from ml.detector.features import BodyFeatures, forward_with_features, supports_features
from ml.detector.heads import ObjregRoIHeads, build_box_head, grouped_like
from ml.detector.pooling import ThreadedMultiScaleRoIAlign

# torchvision's Faster R-CNN defaults for what ModelParams does not expose.
_BOX_FG_IOU, _BOX_BG_IOU, _BOX_POSITIVE_FRACTION = 0.5, 0.5, 0.25
_NEW_CLASS_LOGIT_STD, _NEW_CLASS_BOX_STD = 0.01, 0.001  # init of rows added by add_class


class ClassListError(ValueError):
    """An invalid class list or class name."""


def _check_classes(classes: Sequence[str]) -> list[str]:
    classes = list(classes)
    if not classes:
        raise ClassListError("a detector needs at least one class")
    for name in classes:
        if not isinstance(name, str) or not name.strip():
            raise ClassListError(f"class names must be non-empty strings, got {name!r}")
    seen: set[str] = set()
    dupes = [c for c in classes if c in seen or seen.add(c)]
    if dupes:
        raise ClassListError(f"duplicate class name(s): {', '.join(sorted(set(dupes)))}")
    return classes


def _anchor_generator(params: ModelParams, num_maps: int) -> AnchorGenerator:
    """One size per map when there are as many sizes as maps (FPN style), else all sizes on each."""
    if len(params.anchor_sizes) == num_maps and num_maps > 1:
        sizes = tuple((int(s),) for s in params.anchor_sizes)
    else:
        sizes = (tuple(int(s) for s in params.anchor_sizes),) * num_maps
    ratios = (tuple(float(r) for r in params.aspect_ratios),) * num_maps
    return AnchorGenerator(sizes=sizes, aspect_ratios=ratios)


class Detector(FasterRCNN):
    """A ``FasterRCNN`` that knows its class names and the :class:`ModelParams` it was built from.

    ``roi_heads`` is an :class:`ObjregRoIHeads` (or the subclass given as ``roi_heads_cls``), so
    F(x) is at ``model.roi_heads.last_features`` and the box loss is
    ``model.roi_heads.box_loss``. Build one with :func:`build_detector`.
    """

    def __init__(
        self,
        classes: Sequence[str],
        params: ModelParams,
        *,
        pretrained_backbone: bool = True,
        roi_heads_cls: type[ObjregRoIHeads] = ObjregRoIHeads,
    ) -> None:
        classes = _check_classes(classes)
        # Initial weights from params.init_seed on a forked RNG: deterministic, and the
        # caller's global RNG stream is left as it was.
        with torch.random.fork_rng(devices=[]):
            torch.manual_seed(params.init_seed)
            self._build(classes, params, pretrained_backbone, roi_heads_cls)
        # oneDNN's CPU convolutions run 10-13 % faster on NHWC weights (training and inference);
        # ``to(device)`` and ``load_state_dict`` keep the layout.
        self.to(memory_format=torch.channels_last)
        self.classes: list[str] = classes
        self.params: ModelParams = params
        self.checkpoint_meta: dict | None = None  # the sidecar, when loaded from a checkpoint
        # Feature-magnitude rule for unknown objects (ml.openset.rejection.rejection_rule): kept
        # in the checkpoint; None until a flow fits one.
        self.unknown_rejection: dict | None = None

    def _build(
        self,
        classes: list[str],
        params: ModelParams,
        pretrained_backbone: bool,
        roi_heads_cls: type[ObjregRoIHeads],
    ) -> None:
        spec = build_backbone(
            params.backbone,
            weights_path=params.backbone_weights if pretrained_backbone else None,
            pretrained=params.backbone_weights is not None,
            trainable_layers=params.trainable_backbone_layers,
        )
        num_classes = len(classes) + 1
        box_head, box_predictor = build_box_head(
            params.head, spec.body.out_channels, params.roi_size, params.head_channels, num_classes
        )
        roi_pool = ThreadedMultiScaleRoIAlign(
            featmap_names=list(spec.roi_featmap_names),
            output_size=params.roi_size,
            sampling_ratio=2,
        )
        super().__init__(
            spec.body,
            num_classes=None,
            min_size=params.min_size,
            max_size=params.max_size,
            rpn_anchor_generator=_anchor_generator(params, spec.num_maps),
            rpn_pre_nms_top_n_train=params.rpn_pre_nms_top_n_train,
            rpn_post_nms_top_n_train=params.rpn_post_nms_top_n_train,
            rpn_pre_nms_top_n_test=params.rpn_pre_nms_top_n_test,
            rpn_post_nms_top_n_test=params.rpn_post_nms_top_n_test,
            rpn_batch_size_per_image=params.rpn_batch_size_per_image,
            box_roi_pool=roi_pool,
            box_head=box_head,
            box_predictor=box_predictor,
            box_score_thresh=params.box_score_thresh,
            box_nms_thresh=params.box_nms_thresh,
            box_detections_per_img=params.box_detections_per_img,
            box_batch_size_per_image=params.box_batch_size_per_image,
            image_mean=list(spec.image_mean),
            image_std=list(spec.image_std),
        )
        # Same modules, our RoIHeads class (explicit values: torchvision's defaults).
        self.roi_heads = roi_heads_cls(
            roi_pool,
            box_head,
            box_predictor,
            _BOX_FG_IOU,
            _BOX_BG_IOU,
            params.box_batch_size_per_image,
            _BOX_POSITIVE_FRACTION,
            None,
            params.box_score_thresh,
            params.box_nms_thresh,
            params.box_detections_per_img,
        )
        self.roi_heads.one_name_iou = params.box_one_name_iou

    def forward(self, images, targets=None):
        """torchvision's forward; items that are :class:`~ml.detector.features.BodyFeatures`
        (a frozen body's cached maps) skip the transform and the body. An inference with
        ``roi_heads.return_features`` also gives each detection's ``body_features``
        (:func:`~ml.detector.features.pool_body`) on an FPN backbone."""
        features_out = not self.training and self.roi_heads.return_features
        if any(isinstance(item, BodyFeatures) for item in images) or (
                features_out and supports_features(self)):
            return forward_with_features(self, images, targets)
        return super().forward(images, targets)

    @property
    def num_classes(self) -> int:
        """Number of outputs incl. the background (``len(classes) + 1``)."""
        return len(self.classes) + 1

    @property
    def class_groups(self) -> list[int]:
        """Logit rows per add_class generation (first: background + base classes); see heads."""
        return list(self.roi_heads.box_predictor.cls_score.row_groups)

    def set_class_groups(self, groups: Sequence[int]) -> None:
        """Restore the row groups of a grown model (``load_checkpoint`` does this)."""
        groups = tuple(int(g) for g in groups)
        if sum(groups) != self.num_classes or any(g < 1 for g in groups):
            raise ClassListError(f"class groups {list(groups)} do not add up to {self.num_classes}")
        predictor = self.roi_heads.box_predictor
        predictor.cls_score.row_groups = groups
        predictor.bbox_pred.row_groups = tuple(4 * g for g in groups)

    def label_of(self, name: str) -> int:
        """The 1-based label of class ``name``."""
        try:
            return self.classes.index(name) + 1
        except ValueError:
            raise ClassListError(f"class '{name}' is not one of {self.classes}") from None

    def name_of(self, label: int) -> str:
        """The class name of 1-based ``label`` ('background' for 0)."""
        return "background" if label == 0 else self.classes[label - 1]


def build_detector(
    classes: Sequence[str],
    model: ModelParams,
    *,
    pretrained_backbone: bool = True,
    roi_heads_cls: type[ObjregRoIHeads] = ObjregRoIHeads,
) -> Detector:
    """A new detector for ``classes`` (label i = classes[i-1], 0 = background).

    Args:
        classes: the known class names, in label order.
        model: the ``model`` section of params.
        pretrained_backbone: load ``model.backbone_weights`` when set (``load_checkpoint`` passes
            False: the checkpoint holds every weight).
        roi_heads_cls: an :class:`ObjregRoIHeads` subclass, e.g. one with an open-set loss.
    """
    return Detector(
        classes, model, pretrained_backbone=pretrained_backbone, roi_heads_cls=roi_heads_cls
    )


def _grow_rows(layer: nn.Module, rows: int, std: float, generator: torch.Generator) -> nn.Module:
    """A copy of grouped ``layer`` with a new row group of ``rows`` outputs; old rows copied."""
    weight, bias = layer.weight.detach(), layer.bias.detach()
    extra_w = torch.randn((rows, *weight.shape[1:]), generator=generator, dtype=torch.float32)
    extra_w = (extra_w * std).to(device=weight.device, dtype=weight.dtype)
    grown = grouped_like(layer, weight.shape[0] + rows).to(device=weight.device, dtype=weight.dtype)
    with torch.no_grad():
        grown.weight.copy_(torch.cat([weight, extra_w], dim=0))
        grown.bias.copy_(torch.cat([bias, torch.zeros(rows, dtype=bias.dtype, device=bias.device)]))
    grown.weight.requires_grad_(layer.weight.requires_grad)
    grown.bias.requires_grad_(layer.bias.requires_grad)
    grown.row_groups = (*layer.row_groups, rows)
    return grown


def add_class(model: Detector, name: str, *, seed: int = 0) -> Detector:
    """A copy of ``model`` with one more class ``name`` (label ``len(model.classes) + 1``).

    The predictor's class-logit rows and box-regression rows of the old classes are copied; the
    new class's rows are drawn small and zero-mean (std 0.01 logits, 0.001 box deltas, bias 0,
    seeded by ``seed``) and form a new row group (see :mod:`ml.detector.heads`). Before any
    training step, the old classes' *logits* and box deltas are bit-identical to ``model``'s
    for the same input. Their softmax *scores* are not: the new
    logit joins the normalisation, so old scores drop slightly (by about 1/(K+1) at most while
    the new row is near zero). ``model`` itself is left unchanged.

    Raises:
        ClassListError: ``name`` is empty or already a class.
    """
    _check_classes([*model.classes, name])
    grown = copy.deepcopy(model)
    predictor = grown.roi_heads.box_predictor
    generator = torch.Generator().manual_seed(seed)
    predictor.cls_score = _grow_rows(predictor.cls_score, 1, _NEW_CLASS_LOGIT_STD, generator)
    predictor.bbox_pred = _grow_rows(predictor.bbox_pred, 4, _NEW_CLASS_BOX_STD, generator)
    # The grown 1x1 layers must share the model's NHWC layout: oneDNN picks its kernel by the
    # layout, and another kernel would change the old logits in the last bits.
    grown.to(memory_format=torch.channels_last)
    grown.classes = [*model.classes, name]
    grown.checkpoint_meta = None  # no longer the model its checkpoint describes
    grown.unknown_rejection = None  # fitted on the old classes' features: refit after training
    return grown
