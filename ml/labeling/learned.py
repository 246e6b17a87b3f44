"""The learned class-agnostic labeler: a Faster R-CNN whose one class is "object", trained on the
base data relabelled as "object". The paper (Sect. 5) starts it from the base model's weights and
trains only the classifier part (the RoI box head + predictor); by default it starts fresh on the
ImageNet body instead and trains as the detector does.

* :func:`relabel_as_object`: base manifest -> every object box becomes class ``object``.
* :func:`labeler_from_base`: base checkpoint -> one-class detector, base weights copied, the
  "object" row of the predictor initialised from the mean of the base classes' rows, everything
  outside ``trainable`` frozen.
* :func:`fresh_labeler`: base checkpoint -> a new one-class detector of its architecture, the
  ImageNet body where the backbone ships one (``init="fresh"``, the default: trained as the
  detector is, it labels unseen ETH-80 instances at 0.90 mean IoU where the paper's start
  from the base's classifier part reached 0.43-0.55; ``docs/labelling.md``).
* :func:`train_learned_labeler`: one of the two starts + ``ml.engine.train_detector``.
* :class:`LearnedLabeler`: the :class:`~ml.labeling.types.Labeler` over such a checkpoint.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd
import torch
from torch import nn

from ml.config import LabelParams, TrainParams
from ml.detector.checkpoint import load_checkpoint
from ml.detector.model import Detector, build_detector
from ml.engine.runner import TrainResult, train_detector
from ml.engine.trainer import HookBase
from ml.labeling.base import BaseLabeler
from ml.labeling.types import Box, Proposal

OBJECT = "object"
TRAINABLE = ("predictor", "roi_heads", "heads", "all")
INITS = ("fresh", "base")


def relabel_as_object(manifest: pd.DataFrame, include_unknown: bool = True) -> pd.DataFrame:
    """A copy of ``manifest`` where every known object (and with ``include_unknown`` every boxed
    unknown object: an object is an object) is class ``object``; background rows stay."""
    out = manifest.copy()
    has_box = out[["x1", "y1", "x2", "y2"]].notna().all(axis=1)
    objects = out["role"] == "known"
    if include_unknown:
        objects |= (out["role"] == "unknown") & has_box
    out.loc[objects, "class_name"] = OBJECT
    out.loc[objects, "role"] = "known"
    if "class_id" in out.columns:
        out.loc[objects, "class_id"] = 0
    unknown_left = out["role"] == "unknown"
    out.loc[unknown_left, "role"] = "background"  # unboxed unknowns: pictures without an object
    return out


def trainable_modules(model: Detector, trainable: str) -> list[nn.Module]:
    """The parts of ``model`` that ``trainable`` names (see ``LabelParams.learned_trainable``)."""
    if trainable not in TRAINABLE:
        raise ValueError(f"trainable must be one of {', '.join(TRAINABLE)}, got {trainable!r}")
    if trainable == "predictor":
        return [model.roi_heads.box_predictor]
    if trainable == "roi_heads":
        return [model.roi_heads]
    if trainable == "heads":
        return [model.roi_heads, model.rpn]
    return [model]


def freeze_except(model: Detector, trainable: str) -> list[nn.Module]:
    """Freeze every parameter outside ``trainable``; returns the norm layers left frozen (their
    running statistics must not move either: :class:`FrozenNorms` keeps them in eval mode)."""
    keep = trainable_modules(model, trainable)
    model.requires_grad_(trainable == "all")
    for module in keep:
        module.requires_grad_(True)
    kept = {id(m) for part in keep for m in part.modules()}
    return [
        m for m in model.modules()
        if isinstance(m, nn.modules.batchnorm._BatchNorm) and id(m) not in kept
    ]


class FrozenNorms(HookBase):
    """Keeps the given batch-norm layers in eval mode throughout training (the trainer puts the
    whole model in train mode; evaluations switch it back and forth)."""

    def __init__(self, norms: Sequence[nn.Module]) -> None:
        self.norms = list(norms)

    def _freeze(self) -> None:
        for m in self.norms:
            m.eval()

    def before_train(self) -> None:
        self._freeze()

    def before_step(self) -> None:
        self._freeze()


def _init_object_rows(labeler: Detector, base: Detector) -> None:
    """Predictor rows of ``labeler`` (background, object) from ``base``'s: background copied,
    object = the mean over the base classes (a class-agnostic start for "any base object")."""
    src, dst = base.roi_heads.box_predictor, labeler.roi_heads.box_predictor
    with torch.no_grad():
        for name, rows_per_class in (("cls_score", 1), ("bbox_pred", 4)):
            s, d = getattr(src, name), getattr(dst, name)
            w = s.weight.detach().reshape(base.num_classes, rows_per_class, *s.weight.shape[1:])
            b = s.bias.detach().reshape(base.num_classes, rows_per_class)
            d.weight.copy_(torch.cat([w[0], w[1:].mean(dim=0)], dim=0).reshape(d.weight.shape))
            d.bias.copy_(torch.cat([b[0], b[1:].mean(dim=0)], dim=0).reshape(d.bias.shape))


def labeler_from_base(base: Detector | str | Path, trainable: str = "roi_heads") -> Detector:
    """A one-class ("object") detector with ``base``'s architecture and weights; the predictor's
    object rows start as the mean of the base classes' rows; parameters outside ``trainable``
    are frozen (``requires_grad`` False)."""
    if not isinstance(base, Detector):
        base = load_checkpoint(base)
    model = build_detector([OBJECT], base.params, pretrained_backbone=False)
    state = {k: v for k, v in base.state_dict().items()
             if not k.startswith("roi_heads.box_predictor.")}
    missing, unexpected = model.load_state_dict(state, strict=False)
    if unexpected or any(not k.startswith("roi_heads.box_predictor.") for k in missing):
        raise ValueError(f"base model does not fit: missing {missing[:3]}, unexpected "
                         f"{unexpected[:3]}")
    _init_object_rows(model, base)
    freeze_except(model, trainable)
    return model


def fresh_labeler(base: Detector | str | Path) -> Detector:
    """A new one-class ("object") detector with ``base``'s model params: its body from the
    packaged ImageNet weights where ``model.backbone_weights`` names them (else random), the
    rest new; what trains is what the detector's own recipe trains
    (``model.trainable_backbone_layers`` and everything above the body)."""
    if not isinstance(base, Detector):
        base = load_checkpoint(base)
    return build_detector([OBJECT], base.params)


@dataclass(frozen=True)
class LabelerTraining:
    """What :func:`train_learned_labeler` produced."""

    checkpoint: Path  # the labeler to use (best evaluated, else last)
    result: TrainResult
    init: str  # fresh or base (see :data:`INITS`)
    trainable: str  # what trained on top of the base (init base); "model" for a fresh start
    images: int  # training images

    def summary(self) -> dict[str, Any]:
        """JSON-able: the checkpoint, steps, seconds, why it stopped, images, the start and
        what trained."""
        return {"checkpoint": str(self.checkpoint), "steps": self.result.steps,
                "seconds": self.result.seconds, "stop_reason": self.result.stop_reason,
                "images": self.images, "init": self.init, "trainable": self.trainable}


def train_learned_labeler(
    base_checkpoint: str | Path | Detector,
    manifest: pd.DataFrame,
    data_root: str | Path,
    train: TrainParams,
    out_dir: str | Path,
    *,
    init: str = "fresh",
    trainable: str = "roi_heads",
    include_unknown: bool = True,
    mlflow_client: Any | None = None,
    run_id: str | None = None,
    progress: bool | None = None,
    extra: dict[str, Any] | None = None,
    hooks: Sequence[HookBase] = (),
) -> LabelerTraining:
    """Train the class-agnostic labeler on ``manifest`` (the base data, with the registered
    objects' capture views) relabelled as "object".

    Args:
        base_checkpoint: the base detector (a checkpoint path or the model itself): where
            ``init="base"`` starts, and whose architecture ``init="fresh"`` builds anew.
        manifest / data_root: the base dataset (``ml.dataset.schema`` rows, paths under
            ``data_root``); its ``train`` split is trained on, ``val`` (when present) watched.
        train: the ``train`` section (time budget, lr, augmentation ...).
        out_dir: where the engine writes ``last.pt`` / ``best.pt``.
        init: ``fresh`` (:func:`fresh_labeler`) or ``base`` (:func:`labeler_from_base`; see
            ``LabelParams.learned_init``).
        trainable: which part learns on top of the base (``init="base"`` only;
            ``LabelParams.learned_trainable``; the paper: the classifier part = ``roi_heads``).
        include_unknown: boxed unknown objects count as "object" too.
        mlflow_client / run_id: log the run there (both or neither).
        extra: JSON facts for the checkpoint sidecar (base version, data version ...).
        hooks: further engine hooks (e.g. snapshots), run after the built-in ones.
    """
    if init not in INITS:
        raise ValueError(f"init must be one of {', '.join(INITS)}, got {init!r}")
    if init == "fresh":
        model, trainable = fresh_labeler(base_checkpoint), "model"
    else:
        model = labeler_from_base(base_checkpoint, trainable)
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)
             and not any(p.requires_grad for p in m.parameters())]
    data = relabel_as_object(manifest, include_unknown=include_unknown)
    base_ref = str(base_checkpoint) if not isinstance(base_checkpoint, Detector) else "in-memory"
    result = train_detector(
        model,
        data,
        data_root,
        train,
        out_dir=out_dir,
        mlflow_client=mlflow_client,
        run_id=run_id,
        progress=progress,
        hooks=[FrozenNorms(norms), *hooks],
        checkpoint_extra={"role": "labeler", "base_checkpoint": base_ref, "init": init,
                          "trainable": trainable, **(extra or {})},
    )
    checkpoint = result.best_checkpoint_path or result.checkpoint_path
    if checkpoint is None:
        raise RuntimeError("labeler training wrote no checkpoint")
    images = int(data.loc[data["split"] == "train", "image"].nunique())
    return LabelerTraining(Path(checkpoint), result, init, trainable, images)


def _to_box(values: np.ndarray, width: int, height: int) -> Box:
    x1, y1, x2, y2 = (float(v) for v in values)
    return (max(0, math.floor(x1)), max(0, math.floor(y1)),
            min(width, math.ceil(x2)), min(height, math.ceil(y2)))


class LearnedLabeler(BaseLabeler):
    """Boxes from a class-agnostic detector checkpoint (every class it knows counts as object).

    Detections scoring at least ``learned_score_thresh`` are the candidates (best first); the
    confidence is the best score. ``merge: auto`` means the paper's merge of all candidates.
    """

    name = "learned"
    default_merge = "all"

    def __init__(
        self,
        params: LabelParams | None = None,
        checkpoint: str | Path | Detector | None = None,
        device: str = "cpu",
        batch_size: int = 4,
    ) -> None:
        super().__init__(params)
        source = checkpoint if checkpoint is not None else self.params.learned_checkpoint
        if source is None:
            raise ValueError(
                "the learned labeler needs a checkpoint: set label.learned_checkpoint or pass "
                "one (train it with train_learned_labeler)"
            )
        model = source if isinstance(source, Detector) else load_checkpoint(source)
        self.model = model.to(device).eval()
        self.device = torch.device(device)
        self.batch_size = batch_size

    def propose(self, image: np.ndarray, reference: np.ndarray | None = None) -> Proposal:
        return self.propose_many([image], reference)[0]

    @torch.inference_mode()
    def propose_many(
        self, images: Sequence[np.ndarray], reference: np.ndarray | None = None
    ) -> list[Proposal]:
        out: list[Proposal] = []
        thresh = self.params.learned_score_thresh
        for start in range(0, len(images), self.batch_size):
            chunk = images[start : start + self.batch_size]
            tensors = [
                torch.from_numpy(np.ascontiguousarray(im[..., ::-1])).permute(2, 0, 1)
                .to(self.device, torch.float32).div_(255.0)
                for im in chunk
            ]
            for im, det in zip(chunk, self.model(tensors), strict=True):
                h, w = im.shape[:2]
                scores = det["scores"].cpu().numpy()
                order = np.argsort(-scores, kind="stable")
                boxes_np = det["boxes"].cpu().numpy()
                keep = [int(i) for i in order if scores[i] >= thresh]
                boxes = tuple(_to_box(boxes_np[i], w, h) for i in keep)
                kept_scores = tuple(float(scores[i]) for i in keep)
                valid = [(b, s) for b, s in zip(boxes, kept_scores, strict=True)
                         if b[2] > b[0] and b[3] > b[1]]
                best = float(scores[order[0]]) if len(order) else 0.0
                out.append(Proposal(tuple(b for b, _ in valid), tuple(s for _, s in valid),
                                    best if valid else 0.0))
        return out
