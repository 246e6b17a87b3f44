"""OpenSetRoIHeads: the loss dict by hand, the class means, scores, checkpoints, add_class."""

from __future__ import annotations

import json
import math
from types import SimpleNamespace

import pytest
import torch

from ml.config import LossParams
from ml.detector import add_class, build_detector, load_checkpoint, save_checkpoint
from ml.detector.heads import ObjregRoIHeads
from ml.openset.heads import IntraspreadEpochHook, OpenSetRoIHeads, build_open_set_detector, open_set_hooks
from ml.openset.losses import entropic_open_set_loss

LOGITS = torch.tensor([[0.3, math.log(2.0), 0.0], [5.0, 0.0, 0.0], [0.0, 1.0, 3.0]])
LABELS = [torch.tensor([1, 0]), torch.tensor([2])]
REG = [torch.zeros(2, 4), torch.zeros(1, 4)]
F1 = torch.tensor([[3.0, 4.0], [1.0, 0.0], [0.0, 2.0]])  # norms 5, 1, 2
F2 = torch.tensor([[6.0, 8.0], [0.0, 0.0], [0.0, 5.0]])


def _heads(tiny_params, **loss) -> OpenSetRoIHeads:
    return build_open_set_detector(["apple", "lime"], tiny_params, LossParams(**loss)).roi_heads


def _loss(heads, features):
    return heads.box_loss(LOGITS, torch.zeros(3, 12), LABELS, REG, features)


def test_standard_kind_is_torchvisions_loss(tiny_params):
    losses = _loss(_heads(tiny_params, kind="standard"), F1)
    expected = torch.nn.functional.cross_entropy(LOGITS, torch.tensor([1, 0, 2]))
    assert set(losses) == {"loss_classifier", "loss_box_reg"}
    assert losses["loss_classifier"].item() == pytest.approx(expected.item())


def test_objectosphere_loss_dict_by_hand(tiny_params):
    losses = _loss(_heads(tiny_params, kind="objectosphere", xi=10.0, lambda_o=0.1), F1)
    flat = torch.tensor([1, 0, 2])
    entropic = entropic_open_set_loss(LOGITS[:, 1:], flat).mean().item()
    # sample 0: S over (ln 2, 0) = 2/3 -> -ln(2/3); sample 1: uniform -> ln 2; sample 2: -ln S_2
    by_hand = (-math.log(2 / 3) + math.log(2) - math.log(math.exp(3) / (math.exp(1) + math.exp(3)))) / 3
    assert entropic == pytest.approx(by_hand)
    assert losses["loss_classifier"].item() == pytest.approx(by_hand)
    # known (10-5)^2 = 25, background 1^2 = 1, known (10-2)^2 = 64 -> 0.1 * 90 / 3
    assert losses["loss_objectosphere"].item() == pytest.approx(3.0)
    assert losses["loss_box_reg"].item() == 0.0  # zero deltas, zero targets
    assert "loss_intraspread" not in losses


def test_intraspread_uses_the_running_mean_then_the_previous_epochs_mean(tiny_params):
    heads = _heads(tiny_params, kind="intraspread_objectosphere", lambda_i=1.0)
    assert _loss(heads, F1)["loss_intraspread"].item() == 0.0  # no mean yet
    # running means: class 1 = (3, 4), class 2 = (0, 2): distances 5 and 3 (background 0)
    assert _loss(heads, F2)["loss_intraspread"].item() == pytest.approx((5.0 + 3.0) / 3)
    heads.end_epoch()  # epoch means: class 1 = (4.5, 6), class 2 = (0, 3.5)
    third = _loss(heads, F1)["loss_intraspread"].item()
    assert third == pytest.approx((math.hypot(1.5, 2.0) + 1.5) / 3)


def test_epoch_hook_closes_the_epoch_only_at_its_end(tiny_params):
    model = build_open_set_detector(["apple", "lime"], tiny_params,
                                    LossParams(kind="intraspread_objectosphere"))
    hooks = open_set_hooks(model)
    assert [type(h) for h in hooks] == [IntraspreadEpochHook]
    hook = hooks[0]
    _loss(model.roi_heads, F1)
    hook.trainer = SimpleNamespace(model=model, batch_in_epoch=1, step=1)
    hook.after_step()
    assert not model.roi_heads.means_valid.any()
    hook.trainer.batch_in_epoch = 0
    hook.after_step()
    assert model.roi_heads.means_valid.tolist() == [False, True, True]
    restored = build_open_set_detector(["apple", "lime"], tiny_params,
                                       LossParams(kind="intraspread_objectosphere"))
    fake_hook = SimpleNamespace(_heads=lambda: restored.roi_heads)
    IntraspreadEpochHook.load_state_dict(fake_hook, hook.state_dict())
    assert torch.equal(restored.roi_heads.means, model.roi_heads.means)
    assert open_set_hooks(build_open_set_detector(["a"], tiny_params, LossParams(kind="objectosphere"))) == []


def test_open_set_scores_are_the_known_class_softmax(tiny_params):
    proposals, shapes = [torch.tensor([[0.0, 0.0, 10.0, 10.0]])], [(20, 20)]
    logits = torch.tensor([[100.0, math.log(2.0), 0.0]])  # a huge background logit
    heads = _heads(tiny_params, kind="objectosphere")
    _, scores, labels, _ = heads.postprocess_with_index(logits, torch.zeros(1, 12), proposals, shapes)
    got = dict(zip(labels[0].tolist(), scores[0].tolist(), strict=True))
    assert got == pytest.approx({1: 2 / 3, 2: 1 / 3})
    standard = _heads(tiny_params, kind="standard")
    _, scores, _, _ = standard.postprocess_with_index(logits, torch.zeros(1, 12), proposals, shapes)
    assert scores[0].max().item() < 1e-6  # background wins under the standard loss


@pytest.mark.parametrize("kind", ["standard", "entropic", "objectosphere", "intraspread_objectosphere"])
def test_a_training_step_with_each_kind(tiny_params, batch, kind):
    torch.manual_seed(0)
    model = build_open_set_detector(["apple", "lime"], tiny_params, LossParams(kind=kind, xi=5.0))
    model.train()
    losses = model(*batch)
    total = sum(losses.values())
    assert torch.isfinite(total)
    total.backward()
    assert ("loss_objectosphere" in losses) == (kind in ("objectosphere", "intraspread_objectosphere"))
    assert ("loss_intraspread" in losses) == (kind == "intraspread_objectosphere")


def test_loss_kind_survives_a_checkpoint_and_add_class(tmp_path, tiny_params, batch):
    loss = LossParams(kind="intraspread_objectosphere", xi=50.0, lambda_i=0.5)
    model = build_open_set_detector(["apple", "lime"], tiny_params, loss)
    save_checkpoint(model, tmp_path / "m.pt")
    assert json.loads((tmp_path / "m.json").read_text())["loss"]["kind"] == loss.kind
    loaded = load_checkpoint(tmp_path / "m.pt")
    assert isinstance(loaded.roi_heads, OpenSetRoIHeads) and loaded.roi_heads.loss_params == loss
    grown = add_class(loaded, "kiwi")
    assert grown.roi_heads.loss_params == loss
    grown.train()
    images, targets = batch
    targets = [targets[0], {"boxes": targets[1]["boxes"], "labels": torch.tensor([3])}]
    for _ in range(2):  # the class means grow to the new class count
        assert torch.isfinite(sum(grown(images, targets).values()))
    assert grown.roi_heads.means.shape[0] == 4


def test_old_checkpoints_load_as_the_standard_loss(tmp_path, tiny_params):
    save_checkpoint(build_detector(["apple"], tiny_params), tmp_path / "old.pt")
    assert "loss" not in json.loads((tmp_path / "old.json").read_text())
    assert type(load_checkpoint(tmp_path / "old.pt").roi_heads) is ObjregRoIHeads


def test_a_bad_loss_in_the_sidecar_is_one_line(tmp_path, tiny_params):
    model = build_open_set_detector(["apple"], tiny_params, LossParams(kind="objectosphere"))
    save_checkpoint(model, tmp_path / "m.pt")
    meta = json.loads((tmp_path / "m.json").read_text())
    meta["loss"]["kind"] = "magic"
    (tmp_path / "m.json").write_text(json.dumps(meta))
    with pytest.raises(Exception, match="bad loss params"):
        load_checkpoint(tmp_path / "m.pt")
