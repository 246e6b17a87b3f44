"""Learning without forgetting for the box classifier (Li & Hoiem's LwF, as Shmelkov et al.
apply it to Fast R-CNN): on every RoI a registration trains on, the candidate's old-class
logits (background and the classes the champion knew) are kept close to what the champion's
box head and predictor give for the same pooled RoI features.

The loss is ``weight * T^2 * KL(softmax(teacher / T) || softmax(student_old / T))``, averaged
over the RoIs. The new classes' logits are left out of it, so the new class still grows. Before
the first step it is zero: ``add_class`` keeps the old logits bit-identical. The teacher sees
the candidate's pooled RoI features: its FPN trains at ``learn.backbone_lr_factor`` of the
rate and moves little in a registration, and the frozen body is shared.
"""

from __future__ import annotations

import copy

import torch
import torch.nn.functional as nnf
from torch import nn

from ml.engine.trainer import HookBase


class _Teacher:
    """The champion's box head + predictor, frozen; called as the RoI heads' ``distiller``.
    Not an ``nn.Module``: the student never registers (or saves) it."""

    def __init__(self, head: nn.Module, predictor: nn.Module, weight: float, temperature: float) -> None:
        self.head = copy.deepcopy(head).eval().requires_grad_(False)
        self.predictor = copy.deepcopy(predictor).eval().requires_grad_(False)
        self.weight = weight
        self.temperature = temperature

    def to(self, device: torch.device) -> _Teacher:
        self.head.to(device)
        self.predictor.to(device)
        return self

    def __call__(self, pooled: torch.Tensor, class_logits: torch.Tensor) -> torch.Tensor:
        with torch.no_grad():
            teacher, _ = self.predictor(self.head(pooled.detach()))
        t = self.temperature
        old = teacher.shape[1]
        student = nnf.log_softmax(class_logits[:, :old] / t, dim=1)
        target = nnf.softmax(teacher / t, dim=1)
        return self.weight * t * t * nnf.kl_div(student, target, reduction="batchmean")


class BoxDistillation(HookBase):
    """Installs the champion's classifier as the trained model's ``roi_heads.distiller`` for
    the training, and removes it after.

    Args:
        champion: the model before ``add_class`` (its ``roi_heads`` give the teacher).
        weight: the loss's weight (``learn.distill_weight``).
        temperature: softmax temperature ``T`` (``learn.distill_temperature``).
    """

    def __init__(self, champion: nn.Module, weight: float, temperature: float) -> None:
        self.teacher = _Teacher(champion.roi_heads.box_head, champion.roi_heads.box_predictor,
                                weight, temperature)

    def before_train(self) -> None:
        self.trainer.model.roi_heads.distiller = self.teacher.to(self.trainer.device)

    def after_train(self) -> None:
        self.trainer.model.roi_heads.distiller = None
