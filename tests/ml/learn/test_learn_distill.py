"""LwF for the box classifier: zero before the first step, a gradient after, never saved."""

from __future__ import annotations

import torch

from ml.detector.model import add_class, build_detector
from ml.learn.distill import BoxDistillation, _Teacher
from tests.ml.detector.detector_params import tiny_params


def _batch():
    g = torch.Generator().manual_seed(2)
    images = [torch.rand(3, 72, 96, generator=g) for _ in range(2)]
    targets = [{"boxes": torch.tensor([[10.0, 12.0, 50.0, 60.0]]), "labels": torch.tensor([3])},
               {"boxes": torch.tensor([[30.0, 5.0, 90.0, 40.0]]), "labels": torch.tensor([1])}]
    return images, targets


def _grown():
    champion = build_detector(["a", "b"], tiny_params())
    return champion, add_class(champion, "c")


def test_the_loss_is_zero_before_training_and_pulls_back_after(tmp_path):
    champion, model = _grown()
    model.train()
    model.roi_heads.distiller = _Teacher(champion.roi_heads.box_head, champion.roi_heads.box_predictor,
                                         weight=1.0, temperature=2.0)
    images, targets = _batch()
    losses = model(images, targets)
    assert "loss_distill" in losses
    assert losses["loss_distill"].item() < 1e-6  # add_class kept the old logits
    with torch.no_grad():
        model.roi_heads.box_predictor.cls_score.weight.add_(
            0.5 * torch.randn_like(model.roi_heads.box_predictor.cls_score.weight))
    losses = model(images, targets)
    assert losses["loss_distill"].item() > 1e-4
    losses["loss_distill"].backward()
    grad = model.roi_heads.box_predictor.cls_score.weight.grad
    assert grad is not None and grad[:3].abs().sum() > 0  # the old rows are pulled back
    assert torch.count_nonzero(grad[3:]) == 0  # the new class's row is left free


def test_the_teacher_is_never_part_of_the_model_s_state():
    champion, model = _grown()
    keys = set(model.state_dict())
    hook = BoxDistillation(champion, 1.0, 2.0)

    class _Trainer:  # what the hook reads of the trainer
        device = torch.device("cpu")

    _Trainer.model = model
    hook.trainer = _Trainer()
    hook.before_train()
    assert model.roi_heads.distiller is hook.teacher
    assert set(model.state_dict()) == keys
    assert not any(p.requires_grad for p in hook.teacher.head.parameters())
    hook.after_train()
    assert model.roi_heads.distiller is None
