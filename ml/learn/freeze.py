"""What trains while a new object is learned: the whole network (the paper's best) or less.

Freezing stops gradients *and* keeps the frozen modules' BatchNorm statistics: a frozen body in
train mode would still drift its running means towards the new object's few images.
"""

from __future__ import annotations

import torch
from torch import nn

from ml.engine.trainer import HookBase

FREEZE_CHOICES = ("none", "backbone", "backbone_fpn", "backbone_fpn_rpn")


def frozen_modules(model: nn.Module, freeze: str) -> list[nn.Module]:
    """The modules ``freeze`` names: ``backbone`` = the backbone's body, ``backbone_fpn`` =
    body + FPN (the whole ``model.backbone``), ``backbone_fpn_rpn`` = those and the RPN (only the
    box head and the predictor learn), ``none`` = nothing."""
    if freeze == "none":
        return []
    if freeze == "backbone":
        return [model.backbone.body]
    if freeze == "backbone_fpn":
        return [model.backbone]
    if freeze == "backbone_fpn_rpn":  # in eval mode the RPN proposes as in service, no loss
        return [model.backbone, model.rpn]
    raise ValueError(f"unknown freeze {freeze!r} (choose from {', '.join(FREEZE_CHOICES)})")


def freeze(model: nn.Module, what: str) -> list[nn.Module]:
    """Turn off gradients of the modules ``what`` names; returns them."""
    modules = frozen_modules(model, what)
    for module in modules:
        module.requires_grad_(False)
    return modules


def batch_norms(model: nn.Module) -> list[nn.Module]:
    """Every BatchNorm layer of ``model`` (a from-scratch body has plain BatchNorm2d)."""
    return [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]


class KeepFrozenInEval(HookBase):
    """Puts the frozen modules in eval mode before every step (the trainer and the early
    stopping evaluation switch the whole model to train mode)."""

    def __init__(self, modules: list[nn.Module]) -> None:
        self.modules = modules

    def before_step(self) -> None:
        for module in self.modules:
            module.eval()


class KeepOldRows(HookBase):
    """Puts the predictor's first ``old_rows`` class rows (background and the old classes) and
    their box rows back after every step (``learn.keep_old_rows``): the layers below still
    learn, and the old outputs move only as their features do.
    The rows share one tensor with the new ones, so they cannot be frozen by ``requires_grad``;
    momentum and weight decay would move them."""

    def __init__(self, predictor: nn.Module, old_rows: int) -> None:
        self.layers = [(predictor.cls_score, old_rows), (predictor.bbox_pred, 4 * old_rows)]
        self.saved = [(layer.weight[:rows].detach().clone(), layer.bias[:rows].detach().clone())
                      for layer, rows in self.layers]

    def after_step(self) -> None:
        with torch.no_grad():
            for (layer, rows), (weight, bias) in zip(self.layers, self.saved, strict=True):
                layer.weight[:rows].copy_(weight)
                layer.bias[:rows].copy_(bias)
