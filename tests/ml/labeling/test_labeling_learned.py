"""The learned class-agnostic labeler: built fresh or from a base checkpoint (classifier part
trained), used as a labeler. A tiny detector on tiny images: this checks the plumbing, not the quality
(the benchmark measures that)."""

from pathlib import Path

import cv2
import numpy as np
import pandas as pd
import pytest
import torch

from ml.config import LabelParams, ModelParams, TrainParams
from ml.detector import build_detector, load_checkpoint, save_checkpoint
from ml.labeling.learned import (
    OBJECT,
    LearnedLabeler,
    fresh_labeler,
    labeler_from_base,
    relabel_as_object,
    train_learned_labeler,
)

TINY = ModelParams(head_channels=16, min_size=64, max_size=96, rpn_pre_nms_top_n_train=60,
                   rpn_post_nms_top_n_train=20, rpn_pre_nms_top_n_test=60,
                   rpn_post_nms_top_n_test=20, rpn_batch_size_per_image=32,
                   box_batch_size_per_image=16, box_score_thresh=0.0, box_detections_per_img=20,
                   anchor_sizes=[16, 32, 64])


@pytest.fixture(scope="module")
def base_model():
    torch.manual_seed(0)
    return build_detector(["disc", "square"], TINY)


@pytest.fixture(scope="module")
def base(tmp_path_factory, base_model) -> Path:
    path = tmp_path_factory.mktemp("base") / "base.pt"
    save_checkpoint(base_model, path)
    return path


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> tuple[Path, pd.DataFrame]:
    root = tmp_path_factory.mktemp("data")
    (root / "images").mkdir()
    rng = np.random.default_rng(0)
    rows = []
    for i in range(6):
        img = np.full((72, 96, 3), 240, np.uint8)
        x, y = int(rng.integers(5, 50)), int(rng.integers(5, 30))
        cv2.rectangle(img, (x, y), (x + 30, y + 30), (40, 40, 200), -1)
        name = f"images/{i}.png"
        cv2.imwrite(str(root / name), img)
        rows.append({"image": name, "class_name": "disc" if i % 2 else "square",
                     "role": "known", "x1": x, "y1": y, "x2": x + 31, "y2": y + 31,
                     "split": "train"})
    rows.append({"image": "images/0.png", "class_name": "blob", "role": "unknown",
                 "x1": 1.0, "y1": 1.0, "x2": 4.0, "y2": 4.0, "split": "train"})
    return root, pd.DataFrame(rows)


def test_relabel_as_object(data):
    _, manifest = data
    out = relabel_as_object(manifest)
    assert set(out["class_name"]) == {OBJECT} and set(out["role"]) == {"known"}
    only_known = relabel_as_object(manifest, include_unknown=False)
    assert (only_known["role"] == "background").sum() == 1


def test_labeler_starts_from_the_base_weights(base_model):
    labeler = labeler_from_base(base_model, trainable="roi_heads")
    assert labeler.classes == [OBJECT]
    b, lab = base_model.state_dict(), labeler.state_dict()
    shared = [k for k in b if not k.startswith("roi_heads.box_predictor.")]
    assert all(torch.equal(b[k], lab[k]) for k in shared)
    w = base_model.roi_heads.box_predictor.cls_score.weight
    got = labeler.roi_heads.box_predictor.cls_score.weight
    assert torch.allclose(got[1], w[1:].mean(dim=0))  # object row = mean of the class rows
    assert torch.equal(got[0], w[0])  # background row kept
    trainable = {n for n, p in labeler.named_parameters() if p.requires_grad}
    assert trainable and all(n.startswith("roi_heads.") for n in trainable)
    with pytest.raises(ValueError):
        labeler_from_base(base_model, trainable="everything")


def test_training_moves_only_the_classifier_part(base, data, tmp_path):
    root, manifest = data
    trained = train_learned_labeler(
        base, manifest, root, TrainParams(max_steps=2, batch_size=2, warmup_steps=0,
                                          val_fraction=0.0, num_threads=1),
        tmp_path / "out", init="base", trainable="roi_heads",
    )
    assert trained.result.steps == 2 and trained.images == 6
    assert trained.summary()["init"] == "base"
    after = load_checkpoint(trained.checkpoint)
    assert after.classes == [OBJECT]
    before = load_checkpoint(base).state_dict()
    state = after.state_dict()
    changed = {k for k in before if k in state and before[k].shape == state[k].shape
               and not torch.equal(before[k], state[k])}
    assert changed and all(k.startswith("roi_heads.") for k in changed), sorted(changed)[:5]
    # frozen batch-norm statistics stayed put too (running_mean is a buffer, not a parameter)
    assert not any("running_mean" in k for k in changed)

    labeler = LearnedLabeler(LabelParams(learned_score_thresh=0.0), trained.checkpoint)
    images = [root / f"images/{i}.png" for i in range(3)]
    results = labeler.label(images, batch_size=2)
    assert [r.image for r in results] == images
    for r in results:
        assert 0.0 <= r.confidence <= 1.0
        if r.box is not None:
            assert 0 <= r.box[0] < r.box[2] <= 96 and 0 <= r.box[1] < r.box[3] <= 72


def test_a_fresh_labeler_has_the_bases_architecture_and_the_imagenet_body_not_its_weights(base_model):
    trained_base = build_detector(["disc", "square"], TINY)
    with torch.no_grad():  # a base whose every weight moved away from the packaged ones
        for p in trained_base.parameters():
            p.add_(0.5)
    labeler = fresh_labeler(trained_base)
    assert labeler.classes == [OBJECT] and labeler.params == trained_base.params
    packaged = build_detector([OBJECT], TINY).state_dict()
    state, base_state = labeler.state_dict(), trained_base.state_dict()
    body = [k for k in state if k.startswith("backbone.body.") and state[k].is_floating_point()]
    assert body and all(torch.equal(state[k], packaged[k]) for k in body)
    weights = [k for k in body if k in dict(trained_base.named_parameters())]
    assert weights and not any(torch.equal(state[k], base_state[k]) for k in weights)


def test_a_fresh_labeler_trains_the_detectors_own_trainable_parts(base, data, tmp_path):
    root, manifest = data
    trained = train_learned_labeler(
        base, manifest, root, TrainParams(max_steps=2, batch_size=2, warmup_steps=0,
                                          val_fraction=0.0, num_threads=1),
        tmp_path / "out", init="fresh", trainable="predictor",  # trainable: for init base only
    )
    assert trained.summary()["init"] == "fresh" and trained.trainable == "model"
    start = fresh_labeler(base).state_dict()
    state = load_checkpoint(trained.checkpoint).state_dict()
    changed = {k for k in start if not torch.equal(start[k], state[k])}
    assert any(k.startswith("rpn.") for k in changed) and any(k.startswith("roi_heads.") for k in changed)
    with pytest.raises(ValueError, match="init must be one of"):
        train_learned_labeler(base, manifest, root, TrainParams(max_steps=1), tmp_path / "x", init="warm")
