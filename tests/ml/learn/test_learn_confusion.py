"""The old classes the champion mistakes a new object for, and their extra replay."""

from __future__ import annotations

import pytest
import torch

from ml.config import EvaluateParams, LearnParams
from ml.detector import build_detector
from ml.engine.data import image_records
from ml.learn.candidate import replay_focus
from ml.learn.confusion import confused_repeats, listed_images, mistaken_for
from tests.ml.engine.engine_shapes import CLASSES, make_shapes, tiny_model_params


@pytest.fixture(scope="module")
def shapes(tmp_path_factory):
    root = tmp_path_factory.mktemp("shapes")
    return root, make_shapes(root, per_class=6)


def _naming_everything(name: str):
    """A tiny real detector whose classifier calls every region ``name``."""
    model = build_detector(CLASSES, tiny_model_params()).eval()
    cls_score = model.roi_heads.box_predictor.cls_score
    with torch.no_grad():
        cls_score.weight.zero_()
        cls_score.bias.fill_(-10.0)
        cls_score.bias[1 + CLASSES.index(name)] = 10.0
    return model


def test_the_champion_that_names_a_view_square_has_mistaken_it_for_square(shapes):
    root, manifest = shapes
    discs = [r for r in image_records(manifest, CLASSES) if r.group == "disc"]
    shares = mistaken_for(_naming_everything("square"), discs[:4], root, score_threshold=0.5)
    assert shares == {"square": 1.0}
    assert mistaken_for(_naming_everything("square"), [], root, 0.5) == {}


def test_only_old_classes_seen_often_enough_are_repeated():
    shares = {"banana": 0.5, "lemon": 0.125, "pear": 1.0}
    assert confused_repeats(shares, ["banana", "lemon"], 0.25, 3) == {"banana": 3}
    assert confused_repeats(shares, ["banana", "lemon"], 0.25, 1) == {}
    assert listed_images(["banana", "banana", "lemon", "unknown"], {"banana": 3}) == 8


def test_the_registration_replays_the_mistaken_class_more(shapes):
    root, manifest = shapes
    champion = _naming_everything("square")
    learn = LearnParams(confused_replay_repeats=3, confusion_views=4)
    mistaken, focus, extra = replay_focus(champion, manifest, CLASSES, ["disc"], ["square"], root,
                                          learn, EvaluateParams())
    squares = sum(r.group == "square" for r in image_records(manifest, CLASSES))
    assert mistaken == {"square": 1.0} and focus == {"square": 3} and extra == 2 * squares
    off = replay_focus(champion, manifest, CLASSES, ["disc"], ["square"], root,
                       LearnParams(confused_replay_repeats=1),
                       EvaluateParams())
    assert off == (None, {}, 0)


def test_the_look_reads_the_new_views_maps_that_imprinting_left(shapes, tmp_path):
    """With a feature store, imprinting computes the new views' body maps once; the champion's
    look at those views then runs only its FPN and heads on them, and sees the same."""
    import copy
    import hashlib

    from ml.detector.feature_cache import FeatureStore
    from ml.learn.candidate import imprint

    root, manifest = shapes
    manifest = manifest.assign(sha256=[hashlib.sha256((root / p).read_bytes()).hexdigest()
                                       for p in manifest["image"]])  # the store's keys
    champion = _naming_everything("square")
    grown = copy.deepcopy(champion)  # its body is the champion's, as a frozen registration's is
    store = FeatureStore(grown, tmp_path / "features")
    imprint(grown, manifest, ["disc"], root, contrast=False, store=store)
    discs = sum(r.group == "disc" for r in image_records(manifest, CLASSES))
    assert store.stats["computed"] == discs
    learn = LearnParams(confused_replay_repeats=3, confusion_views=4)
    with_maps = replay_focus(champion, manifest, CLASSES, ["disc"], ["square"], root, learn,
                             EvaluateParams(), store)
    assert store.stats["computed"] == discs and store.stats["hits"] >= 4  # no body ran again
    assert with_maps == replay_focus(champion, manifest, CLASSES, ["disc"], ["square"], root, learn,
                                     EvaluateParams())
