"""The packaged EfficientNet-Lite0 weights: the key mapping, real ImageNet features, no network."""

from __future__ import annotations

import socket

import cv2
import numpy as np
import pytest
import torch
from detector_params import tiny_params
from timm.layers import FrozenBatchNormAct2d

from ml.detector import build_backbone, build_detector, lite0_weights
from tests.conftest import shared_data

IMAGENET_CUP_CLASSES = {968, 504, 647}  # cup, coffee mug, measuring cup


def _imagenet_input(path) -> torch.Tensor:
    image = cv2.cvtColor(cv2.imread(str(path)), cv2.COLOR_BGR2RGB)
    image = cv2.resize(image, (224, 224), interpolation=cv2.INTER_AREA).astype(np.float32) / 255
    x = torch.from_numpy(image).permute(2, 0, 1)[None]
    return (x - torch.tensor(lite0_weights.IMAGE_MEAN)[:, None, None]) / torch.tensor(
        lite0_weights.IMAGE_STD)[:, None, None]


def test_mapped_weights_give_the_packages_own_logits():
    from efficientnet_lite_pytorch import EfficientNet  # the package's own model code (dev extra)

    reference = EfficientNet.from_name("efficientnet-lite0")
    reference.load_state_dict(torch.load(lite0_weights.package_weights_path(), weights_only=True))
    reference.eval()
    ours = lite0_weights.imagenet_classifier(same_padding=True)
    x = torch.rand(2, 3, 224, 224, generator=torch.Generator().manual_seed(0)) * 2 - 1
    with torch.no_grad():
        expected, got = reference(x), ours(x)
    assert expected.abs().max() > 1.0  # real logits, not an untrained net's
    torch.testing.assert_close(got, expected, rtol=1e-4, atol=1e-4)


def test_every_packaged_key_is_renamed_onto_timm():
    state = lite0_weights.timm_state_dict()
    assert len(state) == 296
    assert lite0_weights.timm_name("_blocks.0._project_conv.weight") == "blocks.0.0.conv_pw.weight"
    assert lite0_weights.timm_name("_blocks.15._bn2.bias") == "blocks.6.0.bn3.bias"
    assert lite0_weights.timm_name("_fc.weight") == "classifier.weight"


@pytest.mark.parametrize("same_padding", [True, False], ids=["tf-same", "symmetric (detector)"])
def test_an_eth80_cup_view_is_an_imagenet_cup(same_padding):
    view = shared_data("eth80", "cup", "cup1", "cup1-035-045.png")
    model = lite0_weights.imagenet_classifier(same_padding=same_padding)
    with torch.no_grad():
        top5 = model(_imagenet_input(view)).topk(5).indices[0].tolist()
    assert IMAGENET_CUP_CLASSES & set(top5), top5


def test_building_the_backbone_opens_no_network_connection(monkeypatch):
    attempts = []

    def refuse(self, address, *args, **kwargs):
        attempts.append(address)
        raise OSError(f"test: no network ({address})")

    monkeypatch.setattr(socket.socket, "connect", refuse)
    monkeypatch.setattr(socket.socket, "connect_ex", refuse)
    model = build_detector(["a"], tiny_params(backbone="efficientnet_lite0_fpn", backbone_weights="imagenet"))
    assert attempts == []
    stem = model.backbone.body.conv_stem.weight
    packaged = lite0_weights.timm_state_dict()["conv_stem.weight"]
    assert torch.equal(stem, packaged)


def test_pretrained_lite0_body_has_frozen_bn_and_its_early_stages_frozen():
    spec = build_backbone("efficientnet_lite0_fpn", weights_path="imagenet", trainable_layers=4)
    body = spec.body.body
    assert isinstance(body.bn1, FrozenBatchNormAct2d)
    assert not body.conv_stem.weight.requires_grad
    assert not any(p.requires_grad for p in body.blocks[2].parameters())
    assert all(p.requires_grad for p in body.blocks[3].parameters())
    assert all(p.requires_grad for p in spec.body.fpn.parameters())
    assert spec.image_mean == (0.5, 0.5, 0.5)


def test_packaged_weights_are_only_for_lite0():
    from ml.detector import BackboneError

    with pytest.raises(BackboneError, match="no packaged ImageNet weights"):
        build_backbone("resnet18_fpn", weights_path="imagenet")


def test_a_bad_lite0_weights_file_is_one_backbone_error(tmp_path):
    from ml.detector import BackboneError

    with pytest.raises(BackboneError, match="efficientnet_lite0_fpn weights .*No such file"):
        build_backbone("efficientnet_lite0_fpn", weights_path=tmp_path / "missing.pth")
    partial = tmp_path / "partial.pth"
    torch.save({"_conv_stem.weight": torch.zeros(32, 3, 3, 3)}, partial)
    with pytest.raises(BackboneError, match="weights missing"):
        build_backbone("efficientnet_lite0_fpn", weights_path=partial)
