"""The new class's rows imprinted from its views' box features (ml/learn/imprint.py)."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from ml.detector import build_detector
from ml.detector.model import add_class
from ml.engine.data import DetectionDataset, image_records
from ml.learn.imprint import box_features, imprint_new_class
from tests.ml.engine.engine_shapes import CLASSES, make_shapes, tiny_model_params


@pytest.fixture(scope="module")
def shapes(tmp_path_factory):
    root = tmp_path_factory.mktemp("shapes")
    return root, make_shapes(root, per_class=6)


@torch.no_grad()
def _box_logits(model, records, root):
    features = box_features(model, records, root)
    return model.roi_heads.box_predictor(features[:, :, None, None])[0]


def test_imprinting_makes_the_new_class_win_on_its_own_boxes_and_keeps_the_old_rows(shapes):
    root, manifest = shapes
    old = [c for c in CLASSES if c != "disc"]
    champion = build_detector(old, tiny_model_params()).eval()
    grown = add_class(champion, "disc")
    discs = [r for r in image_records(manifest, [*old, "disc"]) if r.group == "disc"]
    before = _box_logits(grown, discs, root)
    assert (before.argmax(dim=1) != grown.label_of("disc")).any()  # a random row does not win yet

    facts = imprint_new_class(grown, "disc", box_features(grown, discs[:4], root), margin=1.0)
    after = _box_logits(grown, discs, root)
    disc = grown.label_of("disc")
    assert facts["boxes"] == len(discs[:4])
    seen = after[: len(discs[:4])]  # the imprinted views: one logit above the best other, on average
    others = torch.cat([seen[:, :disc], seen[:, disc + 1:]], dim=1).max(dim=1).values
    assert float((seen[:, disc] - others).mean()) == pytest.approx(1.0, abs=1e-3)
    assert torch.equal(after[:, :disc], before[:, :disc])  # the old logits are untouched
    deltas = grown.roi_heads.box_predictor.bbox_pred.weight.view(disc + 1, 4, -1)
    assert torch.allclose(deltas[disc], deltas[1:disc].mean(dim=0))  # a class-agnostic box start


@torch.no_grad()
def _with_data_statistics(model, records, root):
    """``model`` (in eval mode) with its BatchNorm statistics taken from ``records``' images:
    through a random mobilenet's 16 blocks with the initial statistics the activations shrink
    to about 1e-8, and every box would have the same features."""
    for norm in (m for m in model.modules() if isinstance(m, torch.nn.BatchNorm2d)):
        norm.reset_running_stats()
        norm.momentum = None  # a plain average over the batches
    model.train()
    images, _ = model.transform([DetectionDataset(records, root)[i][0] for i in range(len(records))])
    model.backbone(images.tensors)
    return model.eval()


def test_imprinting_against_the_old_objects_keeps_the_new_logit_off_them(shapes):
    root, manifest = shapes
    old = [c for c in CLASSES if c != "disc"]
    records = image_records(manifest, [*old, "disc"])
    champion = _with_data_statistics(build_detector(old, tiny_model_params()), records, root)
    discs = [r for r in records if r.group == "disc"]
    olds = [r for r in records if r.group != "disc"]
    wins = {}
    for how in ("mean", "contrast"):
        grown = add_class(champion, "disc")
        negatives = box_features(grown, olds[::2], root) if how == "contrast" else None
        imprint_new_class(grown, "disc", box_features(grown, discs[:4], root), negatives=negatives)
        disc = grown.label_of("disc")
        on_discs, on_olds = _box_logits(grown, discs[:4], root), _box_logits(grown, olds, root)
        best_other = torch.cat([on_discs[:, :disc], on_discs[:, disc + 1:]], dim=1).max(dim=1).values
        assert float((on_discs[:, disc] - best_other).mean()) > 0  # still wins on its own boxes
        wins[how] = float((on_olds.argmax(dim=1) == disc).float().mean())
    assert wins["contrast"] < wins["mean"]  # the mean's row fires on every old box of this tiny model


def test_box_features_from_cached_body_maps_are_those_from_the_pixels(shapes):
    from ml.detector.feature_cache import FeatureStore
    from ml.detector.features import supports_features

    root, manifest = shapes
    model = build_detector(CLASSES, tiny_model_params()).eval()
    assert supports_features(model)
    records = image_records(manifest, CLASSES)[:6]
    store = FeatureStore(model, None)
    from_maps = box_features(model, records, root, maps=lambda r: store.get(r.image, root / r.image))
    assert store.stats["computed"] == len(records)
    torch.testing.assert_close(from_maps, box_features(model, records, root), rtol=1e-4, atol=1e-5)


def test_a_new_class_without_labelled_views_keeps_its_random_rows(shapes):
    from ml.learn.candidate import imprint

    root, manifest = shapes
    old = [c for c in CLASSES if c != "disc"]
    grown = add_class(build_detector(old, tiny_model_params()).eval(), "disc")
    before = grown.roi_heads.box_predictor.cls_score.weight.clone()
    done = imprint(grown, manifest[manifest["class_name"] != "disc"], ["disc"], root, contrast=True)
    assert done == {"disc": {"skipped": "no labelled box in its training views"}}
    assert torch.equal(grown.roi_heads.box_predictor.cls_score.weight, before)


@pytest.mark.parametrize(("n_new", "n_old", "dims"), [(16, 120, 64), (40, 40, 256)])
def test_the_contrast_direction_is_scikit_learns_logistic_regression(n_new, n_old, dims):
    """The imprint's direction solves the objective of scikit-learn's balanced, L2-regularised
    logistic regression: the same optimum, without importing its solver in a registration."""
    from sklearn.linear_model import LogisticRegression

    from ml.learn.imprint import _contrast

    rng = np.random.default_rng(dims)
    new = torch.from_numpy(np.abs(rng.normal(0.6, 1.0, (n_new, dims)))).float()  # after a ReLU
    old = torch.from_numpy(np.abs(rng.normal(0.4, 1.0, (n_old, dims)))).float()
    x = torch.cat([new, old]).double().numpy()
    reference = LogisticRegression(C=1.0, class_weight="balanced", max_iter=5000, tol=1e-10).fit(
        x, [1] * n_new + [0] * n_old).coef_[0]
    ours = _contrast(new, old).double().numpy()
    assert np.dot(ours, reference) / np.linalg.norm(ours) / np.linalg.norm(reference) > 0.99999
    assert np.linalg.norm(ours) == pytest.approx(np.linalg.norm(reference), rel=1e-3)


def test_imprinting_against_old_objects_imports_no_scikit_learn():
    """The solver stays torch's: scikit-learn's import would cost a cold registration 1.5 s."""
    code = ("import sys, torch; from ml.learn.imprint import _contrast; "
            "_contrast(torch.rand(4, 8), torch.rand(6, 8)); print('sklearn' in sys.modules)")
    done = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, timeout=120,
                          cwd=Path(__file__).resolve().parents[3])
    assert done.returncode == 0, done.stderr
    assert done.stdout.strip() == "False"
