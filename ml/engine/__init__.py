"""The training engine: one small loop for base training and new-object learning.

Public API::

    train_detector(model, manifest, data_root, train_params, out_dir=...) -> TrainResult
    Trainer(model, optimizer, loader, device, ...).train()    # the loop, extended by hooks
    HookBase, TimeBudget, Checkpointer, EarlyStopping, ProgressBar, MlflowLogger
    DetectionDataset, image_records, collate, EpochSampler, train_transforms
"""

from ml.engine.data import (
    DetectionDataset,
    EpochSampler,
    ImageRecord,
    ManifestError,
    collate,
    holdout_split,
    image_records,
    read_image,
)
from ml.engine.hooks import Checkpointer, EarlyStopping, MlflowLogger, ProgressBar, TimeBudget
from ml.engine.presets import RandomRot90, train_transforms
from ml.engine.runner import TrainResult, build_optimizer, resolve_device, train_detector
from ml.engine.schedule import BudgetedCosineLR
from ml.engine.trainer import HookBase, Trainer

__all__ = [
    "BudgetedCosineLR",
    "Checkpointer",
    "DetectionDataset",
    "EarlyStopping",
    "EpochSampler",
    "HookBase",
    "ImageRecord",
    "ManifestError",
    "MlflowLogger",
    "ProgressBar",
    "RandomRot90",
    "TimeBudget",
    "TrainResult",
    "Trainer",
    "build_optimizer",
    "collate",
    "holdout_split",
    "image_records",
    "read_image",
    "resolve_device",
    "train_detector",
    "train_transforms",
]
