"""Each loss term against values computed by hand."""

from __future__ import annotations

import math

import pytest
import torch

from ml.openset.losses import entropic_open_set_loss, intraspread_term, objectosphere_term

LN2 = math.log(2.0)


def test_entropic_known_sample_is_minus_log_softmax_of_its_class():
    # logits (ln 2, 0, 0): S = (2/4, 1/4, 1/4)
    logits = torch.tensor([[LN2, 0.0, 0.0], [LN2, 0.0, 0.0]])
    loss = entropic_open_set_loss(logits, torch.tensor([1, 2]))
    assert loss.tolist() == pytest.approx([LN2, math.log(4.0)])


def test_entropic_background_sample_is_mean_minus_log_softmax():
    logits = torch.tensor([[LN2, 0.0, 0.0]])
    # -(1/3)(ln 1/2 + ln 1/4 + ln 1/4) = (ln 2 + 2 ln 4) / 3 = 5 ln 2 / 3
    assert entropic_open_set_loss(logits, torch.tensor([0])).item() == pytest.approx(5 * LN2 / 3)


def test_entropic_background_is_minimal_at_uniform_softmax():
    uniform = entropic_open_set_loss(torch.full((1, 3), 7.0), torch.tensor([0])).item()
    assert uniform == pytest.approx(math.log(3.0))
    skewed = entropic_open_set_loss(torch.tensor([[1.0, 0.0, 0.0]]), torch.tensor([0])).item()
    assert skewed > uniform


def test_entropic_rejects_labels_beyond_the_known_classes():
    with pytest.raises(ValueError, match="exceeds the 2 known classes"):
        entropic_open_set_loss(torch.zeros(1, 2), torch.tensor([3]))


def test_objectosphere_term_by_hand():
    f = torch.tensor([[3.0, 4.0], [3.0, 4.0], [9.0, 12.0]])  # norms 5, 5, 15
    term = objectosphere_term(f, torch.tensor([1, 0, 2]), xi=10.0)
    # known inside the sphere: (10 - 5)^2; background: 5^2; known outside: 0
    assert term.tolist() == pytest.approx([25.0, 25.0, 0.0])


def test_objectosphere_unknown_term_is_minimal_at_zero_magnitude():
    direction = torch.tensor([[0.6, 0.8, 0.0]])
    values = [objectosphere_term(t * direction, torch.tensor([0]), xi=300.0).item()
              for t in (0.0, 0.5, 1.0, 10.0, 300.0)]
    assert values[0] == 0.0
    assert all(a < b for a, b in zip(values, values[1:], strict=False))
    f = torch.zeros(1, 3, requires_grad=True)
    objectosphere_term(f, torch.tensor([0]), xi=300.0).sum().backward()
    assert torch.equal(f.grad, torch.zeros(1, 3))  # a stationary point, and finite


def test_intraspread_is_distance_to_the_class_mean_for_known_only():
    means = torch.tensor([[0.0, 0.0], [1.0, 1.0], [5.0, 5.0]])
    f = torch.tensor([[4.0, 5.0], [4.0, 5.0], [4.0, 5.0]])
    term = intraspread_term(f, torch.tensor([1, 0, 2]), means, torch.tensor([False, True, False]))
    # class 1: ||(1,1) - (4,5)|| = 5; background: 0; class 2 has no mean yet: 0
    assert term.tolist() == pytest.approx([5.0, 0.0, 0.0])


def test_intraspread_does_not_backpropagate_into_the_means():
    means = torch.ones(2, 2, requires_grad=True)
    f = torch.tensor([[4.0, 5.0]], requires_grad=True)
    intraspread_term(f, torch.tensor([1]), means, torch.tensor([False, True])).sum().backward()
    assert means.grad is None and f.grad is not None
