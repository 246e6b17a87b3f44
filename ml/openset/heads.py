"""RoI heads with the paper's open-set classifier loss; box regression unchanged.

:class:`OpenSetRoIHeads` overrides :meth:`ObjregRoIHeads.box_loss` by ``loss_params.kind``:

* ``standard``: torchvision's ``fastrcnn_loss`` (softmax over background + known classes).
* ``entropic``: L_e over the known-class logits; background and unknown-object RoIs (label 0)
  are pushed to a uniform known-class softmax.
* ``objectosphere``: L_e + lambda_o * objectosphere term.
* ``intraspread_objectosphere``: L_o + lambda_i * L_i, mu_c the class means of F(x) from the
  previous epoch (first epoch: the running mean of what was seen so far).

The loss dict holds ``loss_classifier`` (L_e or the cross-entropy), ``loss_box_reg``
(torchvision's smooth-L1, unchanged) and, when used, ``loss_objectosphere`` (already times
lambda_o) and ``loss_intraspread`` (times lambda_i). Every term is the mean over the batch's N
sampled RoIs (torchvision's convention for the classifier loss).

**The background logit and the detection score.** The entropic family has no background
class: the paper's S_c is a softmax over known classes only, and background is "no known class
stands out" (uniform S_c, small ||F||). The predictor keeps its background row (same layers,
checkpoints, ``add_class`` and export as the standard model), but under these losses it gets no
gradient and is masked to ``-inf`` before the softmax at inference. So the detection score of
class c is S_c(x), the known-class softmax, for every open-set kind; under ``standard`` it is
torchvision's softmax over background + known. Both are "probability of class c" in [0, 1] and
are thresholded the same way (0.5 / 0.8 / 0.9). One difference stays: under the entropic
family no proposal scores below 1/|C|, so more low-score detections survive the
``box_score_thresh``; metrics that count detections at *every* score (A-OSE) are therefore
larger by construction, while counts at score >= 0.5 are comparable (1/|C| < 0.5 for |C| >= 3).
The feature magnitude ||F|| is not folded into the score; it is used for rejection
(:mod:`ml.openset.rejection`), so its effect can be measured on its own.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor
from torchvision.models.detection.roi_heads import fastrcnn_loss

from ml.config import LossParams, ModelParams
from ml.detector.heads import ObjregRoIHeads
from ml.detector.model import Detector, build_detector
from ml.engine.trainer import HookBase
from ml.openset.losses import entropic_open_set_loss, intraspread_term, objectosphere_term

OPEN_SET_KINDS = ("entropic", "objectosphere", "intraspread_objectosphere")


class OpenSetRoIHeads(ObjregRoIHeads):
    """:class:`ObjregRoIHeads` whose classifier loss follows ``loss_params`` (see module doc).

    Set the loss with :meth:`set_loss` (``build_open_set_detector`` and ``load_checkpoint`` do).
    Class means for L_i live here (not in the state dict: they are training state, and their
    row count grows with ``add_class``); :class:`IntraspreadEpochHook` closes each epoch.
    """

    def __init__(self, *args, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self.loss_params = LossParams()
        self.means: Tensor | None = None  # [K, D] previous epoch's class means (row = label)
        self.means_valid: Tensor | None = None  # [K] bool
        self._sum: Tensor | None = None  # [K, D] this epoch's running sums
        self._count: Tensor | None = None  # [K]

    def set_loss(self, loss: LossParams) -> None:
        self.loss_params = loss

    @property
    def open_set(self) -> bool:
        return self.loss_params.kind in OPEN_SET_KINDS

    # -- intraspread class means ---------------------------------------------------------------
    def _grow(self, rows: int, dim: int, device: torch.device) -> None:
        """Make the mean/sum tensors ``[rows, dim]`` (new rows empty; add_class grows K)."""
        if self._sum is not None and self._sum.shape == (rows, dim) and self._sum.device == device:
            return

        def pad(t: Tensor | None, shape: tuple[int, ...], dtype) -> Tensor:
            out = torch.zeros(shape, dtype=dtype, device=device)
            if t is not None and (len(shape) == 1 or t.shape[1] == shape[1]):
                n = min(t.shape[0], shape[0])
                out[:n] = t[:n].to(device)
            return out

        self.means = pad(self.means, (rows, dim), torch.float32)
        self.means_valid = pad(self.means_valid, (rows,), torch.bool)
        self._sum = pad(self._sum, (rows, dim), torch.float32)
        self._count = pad(self._count, (rows,), torch.float32)

    def _current_means(self) -> tuple[Tensor, Tensor]:
        """Previous epoch's means where there are some, else this epoch's running mean."""
        running = self._sum / self._count.clamp(min=1).unsqueeze(1)
        running_valid = self._count > 0
        use_prev = self.means_valid
        means = torch.where(use_prev.unsqueeze(1), self.means, running)
        return means, use_prev | running_valid

    def _accumulate(self, features: Tensor, labels: Tensor) -> None:
        known = labels > 0
        f = features.detach()[known].float()
        self._sum.index_add_(0, labels[known], f)
        self._count.index_add_(0, labels[known], torch.ones_like(labels[known], dtype=torch.float32))

    def end_epoch(self) -> None:
        """This epoch's means become mu_c for the next one (classes not seen keep theirs)."""
        if self._sum is None:
            return
        seen = self._count > 0
        self.means[seen] = self._sum[seen] / self._count[seen].unsqueeze(1)
        self.means_valid = self.means_valid | seen
        self._sum.zero_()
        self._count.zero_()

    def intraspread_state(self) -> dict[str, Tensor]:
        if self._sum is None:
            return {}
        return {"means": self.means.cpu(), "means_valid": self.means_valid.cpu(),
                "sum": self._sum.cpu(), "count": self._count.cpu()}

    def load_intraspread_state(self, state: dict[str, Tensor]) -> None:
        if not state:
            return
        self.means, self.means_valid = state["means"].clone(), state["means_valid"].clone()
        self._sum, self._count = state["sum"].clone(), state["count"].clone()

    def training_hooks(self) -> list[HookBase]:
        """Hooks the trainer must run for this loss (see :func:`open_set_hooks`)."""
        return [IntraspreadEpochHook()] if self.loss_params.kind == "intraspread_objectosphere" else []

    # -- loss and scores -----------------------------------------------------------------------
    def box_loss(
        self,
        class_logits: Tensor,
        box_regression: Tensor,
        labels: list[Tensor],
        regression_targets: list[Tensor],
        features: Tensor,
    ) -> dict[str, Tensor]:
        """See :meth:`ObjregRoIHeads.box_loss`; the classifier term follows ``loss_params``."""
        if not self.open_set:
            return super().box_loss(class_logits, box_regression, labels, regression_targets, features)
        # fastrcnn_loss gives the unchanged box regression term (its classifier term is dropped).
        _, loss_box_reg = fastrcnn_loss(class_logits, box_regression, labels, regression_targets)
        flat = torch.cat(labels)
        p = self.loss_params
        losses = {
            "loss_classifier": entropic_open_set_loss(class_logits[:, 1:], flat).mean(),
            "loss_box_reg": loss_box_reg,
        }
        if p.kind in ("objectosphere", "intraspread_objectosphere"):
            losses["loss_objectosphere"] = p.lambda_o * objectosphere_term(features, flat, p.xi).mean()
        if p.kind == "intraspread_objectosphere":
            self._grow(class_logits.shape[1], features.shape[1], features.device)
            means, valid = self._current_means()
            losses["loss_intraspread"] = p.lambda_i * intraspread_term(features, flat, means, valid).mean()
            self._accumulate(features, flat)
        return losses

    def postprocess_with_index(self, class_logits, box_regression, proposals, image_shapes):
        """Scores S_c over known classes under the open-set losses (background logit masked)."""
        if self.open_set:
            class_logits = class_logits.clone()
            class_logits[:, 0] = float("-inf")
        return super().postprocess_with_index(class_logits, box_regression, proposals, image_shapes)


class IntraspreadEpochHook(HookBase):
    """Closes an epoch of the intraspread class means (mu_c = mean F(x) of the epoch just done)."""

    def _heads(self) -> OpenSetRoIHeads:
        return self.trainer.model.roi_heads

    def after_step(self) -> None:
        if self.trainer.batch_in_epoch == 0 and self.trainer.step > 0:
            self._heads().end_epoch()

    def state_dict(self) -> dict:
        return self._heads().intraspread_state()

    def load_state_dict(self, state: dict) -> None:
        self._heads().load_intraspread_state(state)


def build_open_set_detector(
    classes: Sequence[str],
    model: ModelParams,
    loss: LossParams,
    *,
    pretrained_backbone: bool = True,
) -> Detector:
    """A new detector for ``classes`` trained with ``loss`` (any kind, ``standard`` included).

    The loss kind is saved in checkpoints (sidecar ``loss``) and restored by
    :func:`ml.detector.checkpoint.load_checkpoint`; :func:`ml.detector.model.add_class` keeps it.
    """
    detector = build_detector(
        classes, model, pretrained_backbone=pretrained_backbone, roi_heads_cls=OpenSetRoIHeads
    )
    detector.roi_heads.set_loss(loss)
    return detector


def open_set_hooks(model: Detector) -> list[HookBase]:
    """The hooks ``model``'s loss needs in ``train_detector(..., hooks=...)``: for the intraspread
    loss the epoch-end class means (without it mu_c stays the running mean of all epochs)."""
    hooks = getattr(model.roi_heads, "training_hooks", None)
    return list(hooks()) if callable(hooks) else []


def detector_for_loss(classes: Sequence[str], model_params: ModelParams,
                      loss: LossParams | None) -> tuple[Detector, list[HookBase]]:
    """A fresh detector for ``classes`` trained with ``loss`` and the hooks that loss needs:
    torchvision's plain detector and none for the standard loss (or None)."""
    if loss is None or loss.kind == "standard":
        return build_detector(classes, model_params), []
    model = build_open_set_detector(classes, model_params, loss)
    return model, open_set_hooks(model)
