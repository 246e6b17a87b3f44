"""Learning a new object without forgetting the old ones (paper Sect. 3.2 and 5).

Pure library (no Prefect); ``flows/learn_object.py`` composes it:

- :mod:`~ml.learn.merge`: held-out views, what one registration trains on, balanced sampling;
- :mod:`~ml.learn.replay`: the bounded replay memory (iCaRL herding on RoI features);
- :mod:`~ml.learn.freeze`: what trains (all but the backbone body by default);
- :mod:`~ml.learn.candidate`: the champion grown by the new classes, and its timed training;
- :mod:`~ml.learn.scene_scale`: the new object learned at the scenes' object size (paste, zoom);
- :mod:`~ml.learn.budget`: the training's share of the registration's wall-clock budget;
- :mod:`~ml.learn.gate_selection`: the images a registration is judged on (the gates: :mod:`ml.gates`);
- :mod:`~ml.learn.predictions`: a version's gate detections, kept between registrations;
- :mod:`~ml.learn.request`: one learn request as the operator made it.

The names below load their module on first use (PEP 562), so that importing
:mod:`ml.learn.request` on the CLI's quick path does not import torch. No name here is also a
module's name: once that module is imported, the package attribute would be the module.
"""

from importlib import import_module

_HOMES = {
    "BudgetError": "budget", "judging_seconds": "budget", "training_seconds": "budget",
    "FREEZE_CHOICES": "freeze", "KeepFrozenInEval": "freeze",
    "gate_images": "gate_selection", "registration_gate_images": "gate_selection",
    "sheet_images": "gate_selection",
    "balance_repeats": "merge", "holdout_views": "merge", "training_manifest": "merge",
    "ReplayMemory": "replay", "box_features": "replay", "by_class": "replay", "herding": "replay",
    "LearnRequest": "request",
}
__all__ = sorted(_HOMES)


def __getattr__(name: str):
    if name not in _HOMES:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    return getattr(import_module(f"ml.learn.{_HOMES[name]}"), name)
