"""The candidate model of a registration: the champion grown by the classes it lacks."""

from __future__ import annotations

from collections.abc import Sequence

from ml.detector.model import Detector, add_class


def grow_to(champion: Detector, classes: Sequence[str], seed: int = 0) -> tuple[Detector, list[str]]:
    """``champion`` with a new head row group for every name in ``classes`` it does not know
    (in ``classes`` order), and the names added. Usually one: the new object; more when an
    earlier registration stored its data but its model was not promoted, so that class is
    learned again here from its stored views. ``champion`` is left unchanged.

    Raises:
        ValueError: the champion knows a class that ``classes`` does not (retired classes are
            not removed from a model: retrain the base model).
    """
    extra = [c for c in champion.classes if c not in classes]
    if extra:
        raise ValueError(f"the champion knows {', '.join(extra)}, which the dataset no longer has "
                         "active: run `objreg train-base`")
    model, added = champion, []
    for i, name in enumerate(c for c in classes if c not in champion.classes):
        model = add_class(model, name, seed=seed + i)
        added.append(name)
    return model, added
