"""Backbones by name, built from torchvision's parts with ``weights=None`` (never downloaded).

=========================  ===========================================  ============  ==========
name                       body                                         feature maps  out ch.
=========================  ===========================================  ============  ==========
``mobilenet_v3_large_fpn``  as ``fasterrcnn_mobilenet_v3_large_fpn``     '0', '1', 'pool'  256
``resnet18_fpn``            ``resnet_fpn_backbone`` style, layers 2-4   '0', '1', '2', 'pool'  256
``vgg16``                   ``vgg16().features[:-1]`` (conv5_3, /16)    '0'                 512
=========================  ===========================================  ============  ==========

``resnet18_fpn`` returns layers 2-4 (strides 8, 16, 32) plus the max-pool level (64) and so skips
the stride-4 map of ``resnet_fpn_backbone``: four levels for the four default anchor sizes, and
much cheaper on a CPU.

``weights_path`` names a local torchvision ImageNet *classification* state dict
(``torchvision.models.<arch>(weights=...).state_dict()`` saved with ``torch.save``). It is read
with ``torch.load(weights_only=True)`` into the whole classification model before the detection
body is cut out of it, exactly as torchvision's builders do with downloaded weights. As in
torchvision, a pretrained body gets ``FrozenBatchNorm2d`` and 3 trainable stages by default; a
body trained from scratch gets ``BatchNorm2d`` and all stages trainable.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn
from torchvision.models import mobilenet_v3_large, resnet18
from torchvision.models.detection.backbone_utils import (
    _mobilenet_extractor,  # torchvision's own builders use these two (stable since 0.13)
    _resnet_fpn_extractor,
)
from torchvision.models.vgg import cfgs as vgg_cfgs
from torchvision.models.vgg import make_layers as vgg_make_layers
from torchvision.ops.feature_pyramid_network import LastLevelMaxPool
from torchvision.ops.misc import FrozenBatchNorm2d

BACKBONES: tuple[str, ...] = ("mobilenet_v3_large_fpn", "resnet18_fpn", "vgg16")

# Stages that can be trained, counted from the top (torchvision's trainable_backbone_layers).
_MAX_TRAINABLE = {"mobilenet_v3_large_fpn": 6, "resnet18_fpn": 5, "vgg16": 5}
_DEFAULT_TRAINABLE_PRETRAINED = 3
# vgg16().features[:-1]: the first module of each conv block (conv1_1 ... conv5_1).
_VGG_BLOCK_STARTS = (0, 5, 10, 17, 24)


class BackboneError(ValueError):
    """Unknown backbone name, bad trainable layer count or an unusable weights file."""


@dataclass(frozen=True)
class BackboneSpec:
    """A backbone module plus what the detector needs to know about its outputs."""

    body: nn.Module  # has ``out_channels``; returns a Tensor or an OrderedDict of maps
    num_maps: int  # feature maps returned (anchor generator needs one entry per map)
    roi_featmap_names: tuple[str, ...]  # maps RoIAlign pools from (the FPN's 'pool' is not)


class _VGG16Features(nn.Module):
    """``vgg16().features`` without building (and initialising) the 120M-weight classifier.

    Same init as ``torchvision.models.VGG``; an ImageNet ``vgg16`` state dict loads into it (its
    ``classifier.*`` entries are ignored).
    """

    def __init__(self) -> None:
        super().__init__()
        self.features = vgg_make_layers(vgg_cfgs["D"], batch_norm=False)
        for m in self.features.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
                nn.init.constant_(m.bias, 0)


def _load_classifier_weights(model: nn.Module, path: str | Path) -> None:
    path = Path(path)
    if not path.is_file():
        raise BackboneError(f"backbone weights {path}: no such file (weights are never downloaded)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as err:  # noqa: BLE001 - UnpicklingError, RuntimeError, EOFError, ...
        raise BackboneError(f"backbone weights {path}: not a plain state dict ({err})") from None
    for key in ("state_dict", "model"):  # common wrappers
        if isinstance(state, dict) and isinstance(state.get(key), dict):
            state = state[key]
    if not isinstance(state, dict):
        raise BackboneError(f"backbone weights {path}: expected a state dict, got {type(state)}")
    try:
        result = model.load_state_dict(state, strict=False)
    except RuntimeError as err:  # shape mismatches
        raise BackboneError(f"backbone weights {path}: do not fit {type(model).__name__}: {err}") from None
    if result.missing_keys:
        shown = ", ".join(result.missing_keys[:5])
        raise BackboneError(
            f"backbone weights {path}: {len(result.missing_keys)} weights missing ({shown} ...): "
            f"is it a torchvision {type(model).__name__} ImageNet state dict?"
        )


def _trainable(name: str, requested: int | None, pretrained: bool) -> int:
    top = _MAX_TRAINABLE[name]
    if requested is None:
        return _DEFAULT_TRAINABLE_PRETRAINED if pretrained else top
    if not 0 <= requested <= top:
        raise BackboneError(f"{name}: trainable_backbone_layers must be in [0, {top}], got {requested}")
    return requested


def _norm(pretrained: bool) -> Callable[..., nn.Module]:
    return FrozenBatchNorm2d if pretrained else nn.BatchNorm2d


def build_backbone(
    name: str,
    *,
    weights_path: str | Path | None = None,
    pretrained: bool | None = None,
    trainable_layers: int | None = None,
) -> BackboneSpec:
    """Build backbone ``name``.

    Args:
        name: one of :data:`BACKBONES`.
        weights_path: local ImageNet state dict to load, or None.
        pretrained: whether the body is treated as pretrained (frozen BN, default trainable
            stages). Defaults to ``weights_path is not None``. ``load_checkpoint`` passes True
            without a path to rebuild the same structure and then load the whole detector.
        trainable_layers: stages left trainable, None for the default.
    """
    if name not in BACKBONES:
        raise BackboneError(f"unknown backbone '{name}' (known: {', '.join(BACKBONES)})")
    pretrained = weights_path is not None if pretrained is None else pretrained
    trainable = _trainable(name, trainable_layers, pretrained)
    norm = _norm(pretrained)

    if name == "mobilenet_v3_large_fpn":
        net = mobilenet_v3_large(weights=None, norm_layer=norm)
        if weights_path is not None:
            _load_classifier_weights(net, weights_path)
        body = _mobilenet_extractor(net, True, trainable)
        return BackboneSpec(body, num_maps=3, roi_featmap_names=("0", "1"))

    if name == "resnet18_fpn":
        net = resnet18(weights=None, norm_layer=norm)
        if weights_path is not None:
            _load_classifier_weights(net, weights_path)
        body = _resnet_fpn_extractor(
            net, trainable, returned_layers=[2, 3, 4], extra_blocks=LastLevelMaxPool()
        )
        return BackboneSpec(body, num_maps=4, roi_featmap_names=("0", "1", "2"))

    # vgg16: the paper's backbone, conv5_3 at stride 16 (the last max-pool dropped).
    net = _VGG16Features()
    if weights_path is not None:
        _load_classifier_weights(net, weights_path)
    features = net.features[:-1]
    freeze_before = len(features) if trainable == 0 else _VGG_BLOCK_STARTS[5 - trainable]
    for module in list(features)[:freeze_before]:
        module.requires_grad_(False)
    features.out_channels = 512
    return BackboneSpec(features, num_maps=1, roi_featmap_names=("0",))
