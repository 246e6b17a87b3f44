"""t-SNE of RoI features (paper Fig. 5): one point per ground-truth object of a test set.

For every object box (known classes and unknown kinds alike) the detector's own RoI pipeline
computes F(x) on exactly that box (resize -> backbone -> RoIAlign -> box head), and the
predictor says what the detector would call it at the operating threshold: the best known class
if its score (as in :mod:`ml.openset.heads`: softmax incl. background for ``standard``, known-
class softmax for the open-set losses) is >= ``score_threshold``, else ``none``. Points are
coloured by the true class and marked by the predicted one. t-SNE is scikit-learn's.
"""

from __future__ import annotations

from collections.abc import Sequence

import matplotlib

matplotlib.use("Agg")  # no display; figures are written to files / MLflow
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import torch  # noqa: E402
import torch.nn.functional as F  # noqa: E402
from sklearn.manifold import TSNE  # noqa: E402

NONE = "none"
_MARKERS = ["o", "s", "^", "D", "v", "P", "X", "*"]


@torch.inference_mode()
def object_embeddings(
    model: torch.nn.Module,
    items: Sequence[tuple[torch.Tensor, torch.Tensor, Sequence[str]]],
    *,
    score_threshold: float = 0.5,
) -> tuple[np.ndarray, list[str], list[str], np.ndarray]:
    """``(features [M, D], true_names [M], predicted_names [M], feature_norms [M])``.

    Args:
        model: a detector (:class:`ml.detector.model.Detector`, any loss).
        items: per image ``(image [3, H, W] float 0-1, boxes [n, 4] x1 y1 x2 y2, names [n])``.
        score_threshold: below it the predicted name is ``none``.
    """
    was_training = model.training
    model.eval()
    open_set = bool(getattr(model.roi_heads, "open_set", False))
    feats, true_names, pred_names = [], [], []
    device = next(model.parameters()).device
    try:
        for image, boxes, names in items:
            if len(boxes) == 0:
                continue
            images, targets = model.transform([image.to(device)], [{"boxes": boxes.float().to(device)}])
            maps = model.backbone(images.tensors)
            pooled = model.roi_heads.box_roi_pool(maps, [targets[0]["boxes"]], images.image_sizes)
            f = model.roi_heads.box_head(pooled)
            logits, _ = model.roi_heads.box_predictor(f)
            if open_set:
                logits[:, 0] = float("-inf")
            scores = F.softmax(logits, dim=1)[:, 1:]
            best, label = scores.max(dim=1)
            for s, c in zip(best.tolist(), label.tolist(), strict=True):
                pred_names.append(model.classes[c] if s >= score_threshold else NONE)
            feats.append(torch.flatten(f, 1).cpu())
            true_names.extend(names)
    finally:
        model.train(was_training)
    features = torch.cat(feats).numpy() if feats else np.zeros((0, 0), np.float32)
    return features, true_names, pred_names, np.linalg.norm(features, axis=1)


def tsne_figure(
    features: np.ndarray,
    true_names: Sequence[str],
    pred_names: Sequence[str],
    title: str,
    *,
    seed: int = 0,
    size: tuple[float, float] = (4.2, 3.6),
):
    """A matplotlib figure of the 2-D t-SNE of ``features`` ``[M, D]`` (M >= 5)."""
    if len(features) < 5:
        raise ValueError(f"t-SNE needs at least 5 points, got {len(features)}")
    xy = TSNE(n_components=2, perplexity=min(30.0, (len(features) - 1) / 3), init="pca",
              random_state=seed).fit_transform(features)
    fig, ax = plt.subplots(figsize=size, dpi=110)
    colours = plt.get_cmap("tab10")
    true_order = sorted(set(true_names), key=list(true_names).index)
    pred_order = sorted(set(pred_names), key=lambda n: (n == NONE, n))
    t, p = np.asarray(true_names), np.asarray(pred_names)
    for ci, true in enumerate(true_order):
        for mi, pred in enumerate(pred_order):
            sel = (t == true) & (p == pred)
            if sel.any():
                marker = "x" if pred == NONE else _MARKERS[mi % len(_MARKERS)]
                ax.scatter(xy[sel, 0], xy[sel, 1], s=14, c=[colours(ci % 10)], marker=marker,
                           linewidths=0.8)
    for ci, true in enumerate(true_order):  # legend: colour = true class
        ax.scatter([], [], c=[colours(ci % 10)], marker="o", s=14, label=true)
    for mi, pred in enumerate(pred_order):  # legend: marker = predicted class
        ax.scatter([], [], c="grey", marker="x" if pred == NONE else _MARKERS[mi % len(_MARKERS)],
                   s=14, label=f"pred: {pred}")
    ax.legend(fontsize=5.5, loc="best", ncol=2, frameon=False)
    ax.set_title(title, fontsize=8)
    ax.set_xticks([])
    ax.set_yticks([])
    fig.tight_layout()
    return fig
