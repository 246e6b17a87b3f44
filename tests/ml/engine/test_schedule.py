from __future__ import annotations

import math

import pytest
import torch

from ml.engine import BudgetedCosineLR


def _lrs(scheduler, optimizer, n):
    out = []
    for _ in range(n):
        out.append(optimizer.param_groups[0]["lr"])
        optimizer.step()
        scheduler.step()
    return out


def test_warmup_then_cosine_to_the_final_factor():
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=0.1)
    sched = BudgetedCosineLR(opt, total_steps=100, warmup_steps=10, final_factor=0.01)
    lrs = _lrs(sched, opt, 101)
    assert lrs[0] == pytest.approx(0.1 * 1e-3)
    assert all(a < b for a, b in zip(lrs[:10], lrs[1:11], strict=True))  # rising warm-up
    assert lrs[10] == pytest.approx(0.1)
    assert all(a >= b for a, b in zip(lrs[10:-1], lrs[11:], strict=True))  # then falling
    assert lrs[55] == pytest.approx(0.1 * (0.01 + 0.99 * 0.5 * (1 + math.cos(math.pi * 0.5))))
    assert lrs[100] == pytest.approx(0.001)


def test_refitting_the_total_moves_the_end_and_caps_the_warmup():
    opt = torch.optim.SGD([torch.nn.Parameter(torch.zeros(1))], lr=1.0)
    sched = BudgetedCosineLR(opt, total_steps=1_000_000, warmup_steps=50, final_factor=0.0)
    _lrs(sched, opt, 20)
    sched.set_total_steps(40)  # the budget turns out to allow 40 steps
    assert sched.effective_warmup() == 8  # a fifth of the total at most
    lrs = _lrs(sched, opt, 21)
    assert lrs[-1] == pytest.approx(0.0, abs=1e-9)
    state = sched.state_dict()
    assert state["total_steps"] == 40
