from __future__ import annotations

import pickle

import pytest
import torch
import torchvision
from detector_params import tiny_params
from torchvision.ops.misc import FrozenBatchNorm2d

from ml.detector import BackboneError, build_backbone, build_detector


def test_backbone_weights_are_loaded_from_a_local_state_dict(tmp_path):
    net = torchvision.models.resnet18(weights=None)
    with torch.no_grad():
        net.conv1.weight.fill_(0.25)
        net.layer4[1].conv2.weight.fill_(-0.5)
    path = tmp_path / "resnet18_imagenet.pth"
    torch.save(net.state_dict(), path)

    model = build_detector(["a"], tiny_params(backbone="resnet18_fpn", backbone_weights=str(path)))
    body = model.backbone.body
    assert torch.all(body.conv1.weight == 0.25)
    assert torch.all(body.layer4[1].conv2.weight == -0.5)
    # torchvision's rule for a pretrained body: frozen BN, 3 trainable stages
    assert isinstance(body.bn1, FrozenBatchNorm2d)
    assert not body.conv1.weight.requires_grad and not body.layer1[0].conv1.weight.requires_grad
    assert body.layer2[0].conv1.weight.requires_grad


def test_scratch_backbone_trains_everything():
    spec = build_backbone("mobilenet_v3_large_fpn")
    assert all(p.requires_grad for p in spec.body.parameters())
    assert any(isinstance(m, torch.nn.BatchNorm2d) for m in spec.body.modules())
    vgg = build_backbone("vgg16", trainable_layers=3)
    convs = [m for m in vgg.body if isinstance(m, torch.nn.Conv2d)]
    assert len(convs) == 13 and vgg.body.out_channels == 512
    assert not convs[3].weight.requires_grad and convs[4].weight.requires_grad  # conv3_1 on


@pytest.mark.filterwarnings("ignore:Detected pickle protocol:UserWarning")
def test_bad_weights_files_are_refused(tmp_path):
    missing = tmp_path / "nope.pth"
    with pytest.raises(BackboneError, match="no such file"):
        build_backbone("resnet18_fpn", weights_path=missing)
    wrong = tmp_path / "wrong.pth"
    torch.save({"not_a_layer.weight": torch.zeros(2, 2)}, wrong)
    with pytest.raises(BackboneError, match="missing"):
        build_backbone("resnet18_fpn", weights_path=wrong)
    torch.save({"fc.weight": torch.zeros(2, 2)}, wrong)
    with pytest.raises(BackboneError, match="do not fit"):
        build_backbone("resnet18_fpn", weights_path=wrong)
    evil = tmp_path / "evil.pth"
    marker = tmp_path / "pwned"

    class Payload:
        def __reduce__(self):
            return (open, (str(marker), "w"))

    evil.write_bytes(pickle.dumps({"conv1.weight": Payload()}))
    with pytest.raises(BackboneError, match="not a plain state dict"):
        build_backbone("resnet18_fpn", weights_path=evil)
    assert not marker.exists()
