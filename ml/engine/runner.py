"""``train_detector``: wires data, optimizer, schedule, hooks and the loop for one training run.

The same call does base training (``new_classes=()``) and new-object learning (a model grown
with :func:`ml.detector.add_class`, ``new_classes=[name]``, on a manifest that merges the new
object's images with the old ones, as the paper does against forgetting).
"""

from __future__ import annotations

import logging
import os
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd
import torch
from torch.utils.data import DataLoader

from ml.config import TrainParams
from ml.detector.checkpoint import load_checkpoint
from ml.detector.feature_cache import FeatureSource
from ml.detector.model import Detector
from ml.engine.data import (
    DetectionDataset,
    EpochSampler,
    ImageRecord,
    collate,
    holdout_split,
    image_records,
)
from ml.engine.hooks import Checkpointer, EarlyStopping, MlflowLogger, ProgressBar, TimeBudget
from ml.engine.presets import train_transforms
from ml.engine.scenes import ComposeScene, CutoutBank
from ml.engine.schedule import BudgetedCosineLR
from ml.engine.trainer import HookBase, Trainer

log = logging.getLogger(__name__)

_UNBOUNDED_STEPS = 1_000_000  # schedule length until the budget hook has measured a step
_SAMPLE_IMAGES = 4


@dataclass(frozen=True)
class TrainResult:
    """What one training run did."""

    steps: int
    epochs: float
    seconds: float
    stop_reason: str
    final_losses: dict[str, float]
    best_metrics: dict[str, Any]  # the best evaluation record ({} when none ran)
    checkpoint_path: Path | None  # last.pt: the model as training ended
    best_checkpoint_path: Path | None  # best.pt: the best evaluated model (None: no evaluation)
    total_steps_estimate: int | None
    images_per_s: float
    final_lr: float
    evals: list[dict[str, Any]] = field(default_factory=list)
    loss_history: list[tuple[int, dict[str, float]]] = field(default_factory=list)

    def summary(self) -> dict[str, Any]:
        """JSON-able: the checkpoint to use (the best evaluated, else the last), steps, epochs,
        seconds, why it stopped, images per second and the last losses."""
        return {"checkpoint": str(self.best_checkpoint_path or self.checkpoint_path),
                "steps": self.steps, "epochs": round(self.epochs, 2),
                "seconds": round(self.seconds, 1), "stop_reason": self.stop_reason,
                "images_per_s": round(self.images_per_s, 2), "final_losses": self.final_losses}


def resolve_device(name: str = "auto") -> torch.device:
    """``auto``: CUDA when available, else CPU; anything else as ``torch.device(name)``."""
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    return torch.device(name)


def build_optimizer(
    model: torch.nn.Module, train: TrainParams, lr_factors: Mapping[str, float] | None = None
) -> torch.optim.Optimizer:
    """SGD (momentum, weight decay) or AdamW over the trainable parameters.

    ``lr_factors`` maps a parameter-name prefix (e.g. ``"backbone."``) to a multiple of
    ``train.lr`` for the parameters under it (first matching prefix; the rest get ``train.lr``).
    """
    groups: dict[float, list[torch.nn.Parameter]] = {}
    for name, param in model.named_parameters():
        if param.requires_grad:
            factor = next((f for p, f in (lr_factors or {}).items() if name.startswith(p)), 1.0)
            groups.setdefault(factor, []).append(param)
    if not groups:
        raise ValueError("the model has no trainable parameters")
    params = [{"params": ps, "lr": train.lr * f} for f, ps in sorted(groups.items(), reverse=True)]
    if train.optimizer == "sgd":
        return torch.optim.SGD(params, lr=train.lr, momentum=train.momentum, weight_decay=train.weight_decay)
    return torch.optim.AdamW(params, lr=train.lr, weight_decay=train.weight_decay)


def split_records(manifest: pd.DataFrame, classes: Sequence[str], train: TrainParams):
    """``(train_records, held_out_records)``: the manifest's val split when it has one, else
    ``val_fraction`` of the train images per class (seeded)."""
    train_rows = manifest[manifest["split"] == "train"]
    val_rows = manifest[manifest["split"] == "val"]
    records = image_records(train_rows, classes)
    if len(val_rows):
        return records, image_records(val_rows, classes, other_known="unknown")
    return holdout_split(records, train.val_fraction, train.seed)


def repeat_records(records: Sequence[ImageRecord], repeats: Mapping[str, int]) -> list[ImageRecord]:
    """``records`` with each record of group ``g`` listed ``repeats.get(g, 1)`` times (in place)."""
    out: list[ImageRecord] = []
    for record in records:
        n = repeats.get(record.group, 1)
        if n < 1:
            raise ValueError(f"repeat_groups[{record.group!r}] must be >= 1, got {n}")
        out.extend([record] * n)
    return out


def scene_transforms(records: Sequence[ImageRecord], data_root: Path,
                     train: TrainParams) -> dict[str, ComposeScene]:
    """Record group -> the :class:`~ml.engine.scenes.ComposeScene` of ``train``'s scene
    params, for every known class's group; cut-outs from ``records``' boxes, backgrounds from
    its background pictures ({} without any, and the log says why)."""
    backgrounds = sorted({data_root / r.image for r in records if r.group == "background"})
    if not backgrounds:
        log.warning("train.scene_p %.2f: no background pictures in the train split, so no scenes "
                    "(objreg data import DIR --role background)", train.scene_p)
        return {}
    started = time.perf_counter()
    boxes = [(data_root / r.image, box, int(label)) for r in records
             for box, label in zip(r.boxes, r.labels, strict=True)]
    bank = CutoutBank(boxes, train.scene_cutouts_per_class)
    scene = ComposeScene(bank, backgrounds, train.scene_p, train.scene_max_objects,
                         (train.scene_size_min, train.scene_size_max), train.scene_short_side,
                         train.scene_min_visible)
    log.info("scenes: %d cut-outs of %d classes in %.1f s, %d background pictures", len(bank),
             len(bank.labels), time.perf_counter() - started, len(backgrounds))
    groups = {r.group for r in records if len(r.labels)}
    return dict.fromkeys(sorted(groups), scene)


def training_scenes(manifest: pd.DataFrame, classes: Sequence[str], data_root: Path,
                    train: TrainParams) -> dict[str, ComposeScene]:
    """The scene transforms base training composes with on ``manifest``'s train split
    (:func:`scene_transforms`), for other passes over its pictures (the unknown rule's fit);
    {} when ``train.scene_p`` is 0 or there is no background picture."""
    if train.scene_p <= 0:
        return {}
    return scene_transforms(image_records(manifest[manifest["split"] == "train"], classes),
                            data_root, train)


def with_scenes(records: Sequence[ImageRecord], data_root: Path, train: TrainParams,
                group_transforms: Mapping[str, Callable] | None) -> tuple[list[ImageRecord], dict]:
    """``(records, group_transforms)`` as training uses them: with ``train.scene_p`` > 0 and
    background pictures among ``records``, the known groups' scene transforms
    (:func:`scene_transforms`; a group's own transform wins), and the background pictures out
    of the records: they are the scenes' canvases now, not pictures of their own."""
    scenes = scene_transforms(records, data_root, train) if train.scene_p > 0 else {}
    if not scenes:
        return list(records), dict(group_transforms or {})
    return [r for r in records if r.group != "background"], {**scenes, **(group_transforms or {})}


def train_detector(
    model: Detector,
    manifest: pd.DataFrame,
    data_root: str | Path,
    train: TrainParams,
    *,
    out_dir: str | Path,
    new_classes: Sequence[str] = (),
    mlflow_client: Any | None = None,
    run_id: str | None = None,
    log_params: Mapping[str, Any] | None = None,
    progress: bool | None = None,
    resume_from: str | Path | None = None,
    hooks: Sequence[HookBase] = (),
    checkpoint_extra: Mapping[str, Any] | None = None,
    eval_backend: str = "auto",
    repeat_groups: Mapping[str, int] | None = None,
    lr_factors: Mapping[str, float] | None = None,
    group_transforms: Mapping[str, Callable] | None = None,
    features: FeatureSource | None = None,
    sample_images: int = _SAMPLE_IMAGES,
    learning_curve: bool = True,
) -> TrainResult:
    """Train ``model`` in place on the manifest's train split under ``train``'s limits.

    Args:
        model: a detector; its ``classes`` decide which manifest rows are targets.
        manifest: the dataset manifest (one row per box, see ``ml.dataset.schema``).
        data_root: the folder manifest ``image`` paths are relative to (``data/``).
        train: the ``train`` section of params (time budget, optimizer, augmentation ...).
        out_dir: where ``last.pt`` / ``best.pt`` (+ sidecars, trainer state) are written.
        new_classes: classes being learned now (early stopping watches them apart from the old).
        mlflow_client / run_id: log to this run (both or neither).
        log_params: nested params to log (default: ``model`` and ``train`` sections and the
            class lists; ``{}``: log none, e.g. when the caller logs them itself).
        progress: draw a progress bar (None: only on an interactive terminal).
        resume_from: a previous run's ``out_dir``: continue it (weights, optimizer, schedule,
            step, RNG, time already spent).
        hooks: extra hooks, run after the built-in ones.
        checkpoint_extra: JSON facts stored in every checkpoint sidecar.
        eval_backend: COCO backend for the held-out evaluations.
        repeat_groups: image group (the first box's class, "unknown", "background") -> how many
            times its training images appear per epoch (balanced sampling; default once).
        lr_factors: parameter-name prefix -> multiple of ``train.lr`` (see :func:`build_optimizer`).
        group_transforms: image group -> a transform run before the training augmentation on
            that group's images (e.g. :func:`~ml.engine.presets.scene_zoom_out` for new views).
        features: training images served as a frozen body's cached maps (the caller keeps the
            body frozen, see :mod:`ml.detector.feature_cache`).
        sample_images: how many held-out images the MLflow run gets drawn with the trained
            model's detections (``samples/<i>.png``, after training: ~0.2 s an image on a CPU).
        learning_curve: draw the learning curve into the MLflow run after training; False for
            a caller on a clock, who draws it later from the result's ``loss_history`` and
            ``evals`` (:func:`~ml.engine.hooks.log_learning_curve`).
    """
    started = time.perf_counter()
    if (mlflow_client is None) != (run_id is None):
        raise ValueError("give both mlflow_client and run_id, or neither")
    torch.set_num_threads(train.num_threads or os.cpu_count() or 1)
    torch.manual_seed(train.seed)
    device = resolve_device(train.device)

    train_records, val_records = split_records(manifest, model.classes, train)
    if not train_records:
        raise ValueError(f"no training images for classes {model.classes}")
    train_records, group_transforms = with_scenes(train_records, Path(data_root), train,
                                                  group_transforms)
    if repeat_groups:
        train_records = repeat_records(train_records, repeat_groups)
    dataset = DetectionDataset(train_records, data_root, train_transforms(train), seed=train.seed,
                               group_transforms=group_transforms, features=features)
    loader = DataLoader(
        dataset,
        batch_size=train.batch_size,
        sampler=EpochSampler(len(dataset), train.seed),
        collate_fn=collate,
        num_workers=train.num_workers,
        generator=torch.Generator().manual_seed(train.seed),
        pin_memory=device.type == "cuda",
    )

    if resume_from is not None:
        saved = load_checkpoint(Path(resume_from) / "last.pt")
        if saved.classes != model.classes:
            raise ValueError(f"resume: checkpoint classes {saved.classes} != model's {model.classes}")
        model.load_state_dict(saved.state_dict())
    model.to(device)
    optimizer = build_optimizer(model, train, lr_factors)
    cap = [c for c in (train.max_steps, train.max_epochs and train.max_epochs * len(loader)) if c]
    scheduler = BudgetedCosineLR(
        optimizer,
        total_steps=min(cap) if cap else _UNBOUNDED_STEPS,
        warmup_steps=train.warmup_steps,
        final_factor=train.final_lr_factor,
    )
    trainer = Trainer(
        model,
        optimizer,
        loader,
        device,
        scheduler=scheduler,
        max_steps=train.max_steps,
        max_epochs=train.max_epochs,
        time_budget_s=train.time_budget_s,
        grad_clip_norm=train.grad_clip_norm,
        started_at=started,
    )

    checkpointer = Checkpointer(out_dir, every_s=train.checkpoint_every_s, extra=checkpoint_extra)
    early = None
    val_dataset = DetectionDataset(val_records, data_root, include_unknown=True) if val_records else None
    if val_dataset is not None:
        early = EarlyStopping(
            val_dataset,
            new_classes=new_classes,
            every_s=train.eval_every_s,
            patience=train.early_stop_patience,
            min_delta=train.early_stop_min_delta,
            batch_size=train.batch_size,
            max_images=train.early_stop_max_images,
            backend=eval_backend,
            min_fraction=train.early_stop_min_fraction,
        )
    mlflow_hook = None
    if mlflow_client is not None:
        source = val_dataset if val_dataset is not None else DetectionDataset(train_records, data_root)
        samples = [source[i][0] for i in range(min(sample_images, len(source)))]
        mlflow_hook = MlflowLogger(
            mlflow_client,
            run_id,
            params=log_params if log_params is not None else {
                "model": model.params.model_dump(), "train": train.model_dump(),
                "classes": {"known": ",".join(model.classes), "new": ",".join(new_classes)},
            },
            every_steps=train.log_every_steps,
            sample_images=samples,
            learning_curve=learning_curve,
        )
    trainer.register_hooks(
        [TimeBudget(train.time_budget_s), early, checkpointer, ProgressBar(enabled=progress),
         mlflow_hook, *hooks]
    )
    if resume_from is not None:
        trainer.load_state_dict(Checkpointer.load_state(resume_from))

    trainer.train()

    seconds = time.perf_counter() - started
    budget = next(h for h in trainer.hooks if isinstance(h, TimeBudget))
    best = max(
        (e for e in trainer.evals if e.get("is_best")), key=lambda e: e["score"], default={}
    )
    return TrainResult(
        steps=trainer.step,
        epochs=trainer.epoch_float,
        seconds=seconds,
        stop_reason=trainer.stop_reason or "",
        final_losses=dict(trainer.losses),
        best_metrics=dict(best),
        checkpoint_path=checkpointer.last_path,
        best_checkpoint_path=checkpointer.best_path,
        total_steps_estimate=budget.total_steps_estimate,
        images_per_s=trainer.step * train.batch_size / max(seconds, 1e-9),
        final_lr=trainer.lr,
        evals=list(trainer.evals),
        loss_history=list(trainer.loss_history),
    )
