"""Learning a new object without forgetting the old ones (paper Sect. 3.2 and 5).

Pure library (no Prefect); ``flows/learn_object.py`` composes it:

- :mod:`~ml.learn.merge`: held-out views, what one registration trains on, balanced sampling;
- :mod:`~ml.learn.replay`: the bounded replay memory (iCaRL herding on RoI features);
- :mod:`~ml.learn.freeze`: what trains (all but the backbone body by default);
- :mod:`~ml.learn.candidate`: the champion grown by the new classes, and its timed training;
- :mod:`~ml.learn.scene_scale`: the new object learned at the scenes' object size (paste, zoom);
- :mod:`~ml.learn.budget`: the training's share of the registration's wall-clock budget;
- :mod:`~ml.learn.gates`: gate images, the forgetting table and the promotion gates.
"""

from ml.learn.budget import BudgetError, training_seconds
from ml.learn.freeze import FREEZE_CHOICES, KeepFrozenInEval, freeze
from ml.learn.gates import (
    forgetting_table,
    gate_images,
    learn_gate,
    registration_gate_images,
    sheet_images,
)
from ml.learn.merge import balance_repeats, holdout_views, training_manifest
from ml.learn.replay import ReplayMemory, box_features, by_class, herding

__all__ = [
    "FREEZE_CHOICES",
    "BudgetError",
    "KeepFrozenInEval",
    "ReplayMemory",
    "balance_repeats",
    "box_features",
    "by_class",
    "forgetting_table",
    "freeze",
    "gate_images",
    "herding",
    "holdout_views",
    "learn_gate",
    "registration_gate_images",
    "sheet_images",
    "training_manifest",
    "training_seconds",
]
