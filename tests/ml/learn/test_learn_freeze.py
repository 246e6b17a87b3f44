"""What trains while a new object is learned (ml/learn/freeze.py): each freeze leaves what it
names, and the old classes' predictor rows stay the champion's (``learn.keep_old_rows``)."""

from __future__ import annotations

import torch

from ml.detector import build_detector
from ml.detector.model import add_class
from ml.engine import train_detector
from ml.learn.freeze import KeepFrozenInEval, KeepOldRows, freeze
from tests.ml.engine.engine_shapes import CLASSES, make_shapes, tiny_model_params, tiny_train_params


def test_the_old_rows_stay_the_champions_while_the_layers_under_them_learn(tmp_path):
    root = tmp_path / "data"
    manifest = make_shapes(root, per_class=3, size=(96, 64))
    champion = build_detector(CLASSES[:1], tiny_model_params(box_score_thresh=0.0)).eval()
    model = add_class(champion, CLASSES[1])
    before = {k: v.clone() for k, v in model.state_dict().items()}
    hooks = [KeepFrozenInEval(freeze(model, "backbone_fpn_rpn")),
             KeepOldRows(model.roi_heads.box_predictor, len(champion.classes) + 1)]
    # weight decay and momentum act on every row of the predictor's tensors
    params = tiny_train_params(max_steps=3, hflip=0.0, time_budget_s=600.0, optimizer="sgd",
                               lr=0.05, weight_decay=0.01)
    assert train_detector(model, manifest, root, params, out_dir=tmp_path / "out", hooks=hooks).steps == 3

    state = model.state_dict()
    changed = {k for k in before if not torch.equal(before[k], state[k])}
    assert any(k.startswith("roi_heads.box_head.") for k in changed), sorted(changed)
    assert all(k.startswith("roi_heads.") for k in changed), sorted(changed)
    cls = state["roi_heads.box_predictor.cls_score.weight"]
    old = len(champion.classes) + 1  # background + the champion's classes
    assert torch.equal(cls[:old], before["roi_heads.box_predictor.cls_score.weight"][:old])
    assert not torch.equal(cls[old:], before["roi_heads.box_predictor.cls_score.weight"][old:])

    features = torch.rand(5, model.roi_heads.box_predictor.cls_score.in_channels, 1, 1)
    with torch.no_grad():
        grown_logits, grown_boxes = model.roi_heads.box_predictor(features)
        champion_logits, champion_boxes = champion.roi_heads.box_predictor(features)
    assert torch.equal(grown_logits[:, :old], champion_logits)
    assert torch.equal(grown_boxes[:, : 4 * old], champion_boxes)


def test_each_freeze_leaves_training_what_it_names(tmp_path):
    """Three steps under each freeze: the frozen parts' weights and BatchNorm statistics stay
    the champion's, every part it leaves trainable moves."""
    root = tmp_path / "data"
    manifest = make_shapes(root, per_class=3, size=(96, 64))
    parts = {"backbone.body.": "body", "backbone.fpn.": "fpn", "rpn.": "rpn",
             "roi_heads.box_head.": "box_head", "roi_heads.box_predictor.": "predictor"}
    frozen = {"backbone": {"body"}, "backbone_fpn": {"body", "fpn"},
              "backbone_fpn_rpn": {"body", "fpn", "rpn"}}
    for what, still in frozen.items():
        model = add_class(build_detector(CLASSES[:1], tiny_model_params()).eval(), CLASSES[1])
        before = {k: v.clone() for k, v in model.state_dict().items()}
        params = tiny_train_params(max_steps=3, hflip=0.0, time_budget_s=600.0, lr=0.05)
        train_detector(model, manifest, root, params, out_dir=tmp_path / what,
                       hooks=[KeepFrozenInEval(freeze(model, what))])
        state = model.state_dict()
        moved = {part for prefix, part in parts.items()
                 if any(k.startswith(prefix) and not torch.equal(before[k], state[k]) for k in state)}
        assert moved == set(parts.values()) - still, (what, sorted(moved))
