"""What trains while a new object is learned: the whole network (the paper's best) or less.

Freezing stops gradients *and* keeps the frozen modules' BatchNorm statistics: a frozen body in
train mode would still drift its running means towards the new object's few images.
"""

from __future__ import annotations

from torch import nn

from ml.engine.trainer import HookBase

FREEZE_CHOICES = ("none", "backbone", "backbone_fpn")


def frozen_modules(model: nn.Module, freeze: str) -> list[nn.Module]:
    """The modules ``freeze`` names: ``backbone`` = the backbone's body, ``backbone_fpn`` =
    body + FPN (the whole ``model.backbone``), ``none`` = nothing."""
    if freeze == "none":
        return []
    if freeze == "backbone":
        return [model.backbone.body]
    if freeze == "backbone_fpn":
        return [model.backbone]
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
