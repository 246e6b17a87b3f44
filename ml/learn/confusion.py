"""Which old classes the champion takes a new object for: those are the ones the new class
will take detections from (ETH-80's cup from apple and cow, the simulated pear from apple,
lemon or lime, depending on the champion), so a registration replays them more often.

Before training, the champion runs on a few of the new object's training views (never the
held-out ones: they judge the candidate). An old class it detects on at least
``learn.confusion_min_share`` of them, at the operating score, is *confused* with the new
object; its replayed images are listed ``learn.confused_replay_repeats`` times per epoch
(the new views' repeats are sized again so that they still make ``learn.new_share`` of it).
"""

from __future__ import annotations

from collections import Counter
from collections.abc import Mapping, Sequence
from pathlib import Path

from ml.detector.feature_cache import FeatureSource
from ml.detector.model import Detector
from ml.engine.data import ImageRecord
from ml.learn.judge import predictions_on


def mistaken_for(champion: Detector, views: Sequence[ImageRecord], data_root: Path,
                 score_threshold: float, batch_size: int = 4,
                 features: FeatureSource | None = None) -> dict[str, float]:
    """Class -> share of ``views`` on which ``champion`` detects that class at ``score_threshold``
    or above; classes it never detects are left out. ``features``: the views' body maps (of the
    champion's body), so that only its FPN and heads run."""
    if not views:
        return {}
    predictions, _ = predictions_on(champion, views, data_root, batch_size, features=features)
    seen: Counter[str] = Counter()
    for prediction in predictions.values():
        keep = prediction["scores"] >= score_threshold
        seen.update({champion.classes[int(label) - 1] for label in prediction["labels"][keep]})
    return {name: round(seen[name] / len(views), 3) for name in champion.classes if seen[name]}


def confused_repeats(shares: Mapping[str, float], old_classes: Sequence[str], min_share: float,
                     repeats: int) -> dict[str, int]:
    """Repeat groups for the old classes detected on at least ``min_share`` of the views."""
    if repeats <= 1:
        return {}
    return {name: repeats for name in old_classes if shares.get(name, 0.0) >= min_share}


def listed_images(groups: Sequence[str], repeats: Mapping[str, int]) -> int:
    """How many images an epoch lists for records of ``groups`` (one group per image) under
    ``repeats``."""
    return sum(repeats.get(g, 1) for g in groups)
