from __future__ import annotations

import pytest
import torch
from detector_params import tiny_params
from torch import nn
from torchvision.models.detection.roi_heads import RoIHeads

from ml.detector import (
    BACKBONES,
    HEADS,
    BackboneError,
    ClassListError,
    ConvBoxHead,
    ConvPredictor,
    ObjregRoIHeads,
    add_class,
    build_detector,
)


@pytest.mark.parametrize("backbone", BACKBONES)
def test_each_backbone_builds_trains_and_predicts(backbone, images, targets):
    torch.manual_seed(0)
    model = build_detector(["a", "b"], tiny_params(backbone=backbone))
    model.train()
    losses = model(images, targets)
    assert set(losses) == {"loss_classifier", "loss_box_reg", "loss_objectness", "loss_rpn_box_reg"}
    assert all(torch.isfinite(v) for v in losses.values())
    sum(losses.values()).backward()
    model.eval()
    with torch.inference_mode():
        out = model(images)
    assert len(out) == 2
    assert out[0]["boxes"].shape[1] == 4
    assert out[0]["labels"].dtype == torch.int64
    assert out[0]["scores"].shape == out[0]["labels"].shape


def test_conv_head_has_no_linear_and_no_dropout():
    model = build_detector(["a"], tiny_params(head="conv"))
    head = nn.ModuleList([model.roi_heads.box_head, model.roi_heads.box_predictor])
    kinds = {type(m) for m in head.modules()}
    assert not any(issubclass(k, nn.Linear | nn.Dropout | nn.Flatten) for k in kinds), kinds
    assert isinstance(model.roi_heads.box_head, ConvBoxHead)
    assert isinstance(model.roi_heads.box_predictor, ConvPredictor)
    assert model.roi_heads.box_head.fc6.kernel_size == (7, 7)
    assert model.roi_heads.box_head.fc6.padding == (0, 0)
    head = model.roi_heads.box_head
    x = torch.rand(5, model.backbone.out_channels, 7, 7)
    feats = head(x)
    assert feats.shape == (5, 16, 1, 1)  # stays 4-D for the DPU
    head.use_gemm = False  # the convolution op itself (what export runs) computes the same
    assert torch.allclose(head(x), feats, atol=1e-5)
    head.use_gemm = True
    graph = str(torch.export.export(head.eval(), (x,)).graph)  # what the ONNX exporter sees
    assert "aten.conv2d" in graph and "linear" not in graph and "addmm" not in graph


def test_mlp_head_is_torchvisions():
    model = build_detector(["a"], tiny_params(head="mlp"))
    assert type(model.roi_heads.box_head).__name__ == "TwoMLPHead"
    assert any(isinstance(m, nn.Linear) for m in model.roi_heads.box_predictor.modules())


def test_label_mapping_and_class_list():
    model = build_detector(["apple", "lime"], tiny_params())
    assert model.classes == ["apple", "lime"]
    assert model.num_classes == 3
    assert model.label_of("lime") == 2 and model.name_of(2) == "lime"
    assert model.name_of(0) == "background"
    assert model.roi_heads.box_predictor.cls_score.out_channels == 3
    with pytest.raises(ClassListError):
        build_detector(["a", "a"], tiny_params())
    with pytest.raises(ClassListError):
        build_detector([], tiny_params())


def test_initial_weights_follow_init_seed_not_the_global_rng():
    torch.manual_seed(1)
    a = build_detector(["a"], tiny_params())
    torch.manual_seed(2)
    before = torch.get_rng_state()
    b = build_detector(["a"], tiny_params())
    assert torch.equal(before, torch.get_rng_state())  # the caller's RNG stream is untouched
    c = build_detector(["a"], tiny_params(init_seed=1))
    sa, sb, sc = a.state_dict(), b.state_dict(), c.state_dict()
    assert all(torch.equal(sa[k], sb[k]) for k in sa)
    assert not all(torch.equal(sa[k], sc[k]) for k in sa)


def test_unknown_names_are_errors():
    with pytest.raises(ValueError):
        tiny_params(backbone="resnet50")
    with pytest.raises(BackboneError, match="trainable_backbone_layers"):
        build_detector(["a"], tiny_params(backbone="resnet18_fpn", trainable_backbone_layers=6))


def _old_outputs(model, images):
    model.eval()
    with torch.inference_mode():
        model(images)
    rh = model.roi_heads
    return rh.last_class_logits.clone(), rh.last_box_regression.clone(), rh.last_features.clone()


@pytest.mark.parametrize("head", HEADS)
def test_add_class_keeps_old_outputs_bit_identical(head, images):
    torch.manual_seed(0)
    # 3 logit rows -> 4: on this CPU a plain Linear already differs in the last bit there
    model = build_detector(["a", "b"], tiny_params(head=head))
    before = _old_outputs(model, images)
    grown = add_class(model, "c")
    after = _old_outputs(grown, images)
    k = model.num_classes
    assert grown.classes == ["a", "b", "c"] and model.classes == ["a", "b"]
    assert after[0].shape[1] == k + 1 and after[1].shape[1] == 4 * (k + 1)
    assert torch.equal(before[2], after[2])  # same features F(x)
    assert torch.equal(before[0], after[0][:, :k])  # old logits, bit for bit
    assert torch.equal(before[1], after[1][:, : 4 * k])  # old box deltas, bit for bit
    new_rows = grown.roi_heads.box_predictor.cls_score.weight[k:]
    assert new_rows.abs().max() < 0.1 and new_rows.abs().max() > 0
    # twice in a row still leaves the first classes alone
    again = _old_outputs(add_class(grown, "d"), images)
    assert torch.equal(before[0], again[0][:, :k])
    assert grown.class_groups == [k, 1]


def test_add_class_scores_renormalise_but_logits_do_not(images):
    """Softmax scores of old classes drop a little (the new logit joins the sum)."""
    torch.manual_seed(0)
    model = build_detector(["a"], tiny_params())
    logits, _, _ = _old_outputs(model, images)
    grown_logits, _, _ = _old_outputs(add_class(model, "b"), images)
    assert torch.equal(logits, grown_logits[:, :2])
    assert not torch.equal(logits.softmax(-1), grown_logits.softmax(-1)[:, :2])


def test_add_class_rejects_duplicates_and_empty():
    model = build_detector(["a"], tiny_params())
    with pytest.raises(ClassListError, match="duplicate"):
        add_class(model, "a")
    with pytest.raises(ClassListError):
        add_class(model, " ")


def test_features_are_exposed_and_box_loss_replaceable(images, targets):
    class CountingHeads(ObjregRoIHeads):
        calls = 0

        def box_loss(self, class_logits, box_regression, labels, regression_targets, features):
            type(self).calls += 1
            assert features.requires_grad and features.shape == (class_logits.shape[0], 16)
            losses = super().box_loss(class_logits, box_regression, labels, regression_targets, features)
            losses["loss_feature_norm"] = 1e-3 * features.norm(dim=1).mean()
            return losses

    torch.manual_seed(0)
    model = build_detector(["a"], tiny_params(), roi_heads_cls=CountingHeads)
    model.train()
    losses = model(images, targets)
    assert CountingHeads.calls == 1 and "loss_feature_norm" in losses
    assert model.roi_heads.last_labels.shape[0] == model.roi_heads.last_features.shape[0]
    model.eval()
    model.roi_heads.return_features = True
    with torch.inference_mode():
        out = model(images)
    assert out[0]["features"].shape == (len(out[0]["boxes"]), 16)
    idx = out[0]["proposal_index"]
    assert torch.equal(out[0]["features"], model.roi_heads.last_features[idx])


def _heads_inputs() -> tuple:
    """Random box-head outputs for two images' crowded proposals: logits, deltas, proposals,
    image shapes (seeded)."""
    torch.manual_seed(0)
    n = [17, 23]
    logits = torch.randn(sum(n), 3)
    deltas = torch.randn(sum(n), 12) * 0.1
    proposals = [torch.tensor([[5.0, 5.0, 30.0, 30.0]]).repeat(k, 1) + torch.rand(k, 4) * 20 for k in n]
    return logits, deltas, proposals, [(64, 80), (72, 64)]


def test_postprocess_with_index_matches_torchvision(images):
    rh = build_detector(["a", "b"], tiny_params()).eval().roi_heads
    inputs = _heads_inputs()
    ours = rh.postprocess_with_index(*inputs)
    theirs = RoIHeads.postprocess_detections(rh, *inputs)
    for a, b in zip(ours[:3], theirs, strict=True):
        for x, y in zip(a, b, strict=True):
            assert torch.equal(x, y)


def test_one_name_a_box_drops_the_lower_scoring_class_on_the_same_object(images):
    from torchvision.ops import box_iou

    rh = build_detector(["a", "b"], tiny_params(box_one_name_iou=0.7)).eval().roi_heads
    inputs = _heads_inputs()
    one = rh.postprocess_with_index(*inputs)
    rh.one_name_iou = None
    both = rh.postprocess_with_index(*inputs)
    for boxes, scores, labels, plain_boxes in zip(one[0], one[1], one[2], both[0], strict=True):
        assert 0 < len(boxes) < len(plain_boxes)  # names dropped, the objects kept
        assert torch.all(scores[:-1] >= scores[1:])
        iou = box_iou(boxes, boxes)
        other = labels[:, None] != labels[None, :]
        assert not torch.any((iou > 0.7) & other)
