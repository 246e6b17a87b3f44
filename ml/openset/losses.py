"""The paper's open-set loss terms (Sect. 6, Eqs. 1-4), per sample, on plain tensors.

Notation (paper): C the known classes, X_k RoIs of a known class, X_b background and
unknown-object RoIs, S_c the softmax over the *known-class* logits l_c, F(x) the input of the
last layer (the box head's output feature, ``[N, D]``).

Label convention (torchvision's RoI sampling): ``labels`` ``[N]`` int64, 0 = background /
unknown (X_b), ``1..|C|`` = known class (X_k). ``known_logits`` are the ``|C|`` known-class
logits ``[N, |C|]`` (the background logit is not part of these losses).

Every function returns one value per sample, ``[N]``; the RoI heads average over the N sampled
RoIs of the batch (terms that are not defined for a sample, e.g. L_i on X_b, are 0 there).
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor


def _check(known_logits: Tensor, labels: Tensor) -> None:
    if known_logits.dim() != 2 or labels.dim() != 1 or known_logits.shape[0] != labels.shape[0]:
        raise ValueError(f"expected logits [N, C] and labels [N], got {tuple(known_logits.shape)} "
                         f"and {tuple(labels.shape)}")
    if labels.numel() and int(labels.max()) > known_logits.shape[1]:
        raise ValueError(f"label {int(labels.max())} exceeds the {known_logits.shape[1]} known classes")


def entropic_open_set_loss(known_logits: Tensor, labels: Tensor) -> Tensor:
    """L_e (Eq. 1): ``-log S_c(x)`` for x in X_k; ``-(1/|C|) sum_c log S_c(x)`` for x in X_b.

    Args:
        known_logits: ``[N, |C|]`` known-class logits.
        labels: ``[N]`` int64, 0 = X_b, c >= 1 = known class c.
    Returns:
        ``[N]`` per-sample loss.
    """
    _check(known_logits, labels)
    log_s = F.log_softmax(known_logits, dim=1)
    known = labels > 0
    target = (labels - 1).clamp(min=0).unsqueeze(1)
    return torch.where(known, -log_s.gather(1, target).squeeze(1), -log_s.mean(dim=1))


def objectosphere_term(features: Tensor, labels: Tensor, xi: float) -> Tensor:
    """The objectosphere part of L_o (Eq. 2) without lambda_o:
    ``max(xi - ||F(x)||, 0)^2`` for x in X_k; ``||F(x)||^2`` for x in X_b.

    Args:
        features: ``[N, D]`` F(x).
        labels: ``[N]`` int64, 0 = X_b.
        xi: the objectosphere radius (paper: 300).
    Returns:
        ``[N]``.
    """
    if features.dim() != 2 or features.shape[0] != labels.shape[0]:
        raise ValueError(f"expected features [N, D] for {labels.shape[0]} labels, "
                         f"got {tuple(features.shape)}")
    squared = (features**2).sum(dim=1)  # ||F||^2 without a sqrt (its gradient is 0 at F = 0)
    norm = squared.clamp(min=1e-12).sqrt()
    return torch.where(labels > 0, (xi - norm).clamp(min=0) ** 2, squared)


def intraspread_term(features: Tensor, labels: Tensor, means: Tensor, valid: Tensor) -> Tensor:
    """L_i (Eq. 3): ``||mu_c - F(x)||`` for x in X_k of class c; 0 for X_b and for classes
    without a mean yet.

    Args:
        features: ``[N, D]`` F(x).
        labels: ``[N]`` int64, 0 = X_b.
        means: ``[K, D]`` class means indexed by label (row 0, the background, is unused); no
            gradient flows into them.
        valid: ``[K]`` bool, which rows of ``means`` hold a mean.
    Returns:
        ``[N]``.
    """
    if means.dim() != 2 or means.shape[1] != features.shape[1]:
        raise ValueError(f"means {tuple(means.shape)} do not fit features {tuple(features.shape)}")
    if labels.numel() and int(labels.max()) >= means.shape[0]:
        raise ValueError(f"label {int(labels.max())} has no row in means {tuple(means.shape)}")
    use = (labels > 0) & valid[labels]
    dist = (means.detach()[labels] - features).norm(dim=1)
    return torch.where(use, dist, torch.zeros_like(dist))
