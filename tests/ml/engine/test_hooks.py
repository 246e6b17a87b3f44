"""The time-budget hook on a trainer whose clock the test drives: when it stops, and how it
fits the learning-rate schedule's length to the budget."""

from __future__ import annotations

import math

import torch

from ml.engine.hooks import TimeBudget, group_score
from ml.engine.schedule import BudgetedCosineLR
from ml.engine.trainer import STOP_TIME_BUDGET, HookBase


class ClockedTrainer:
    """What TimeBudget reads of a trainer, with a clock that moves only when told."""

    def __init__(self, hooks=(), max_steps=None, max_epochs=None, steps_per_epoch=100):
        self.now, self.step, self.stop_reason = 0.0, 0, None
        self.max_steps, self.max_epochs, self.steps_per_epoch = max_steps, max_epochs, steps_per_epoch
        param = torch.nn.Parameter(torch.zeros(1))
        self.scheduler = BudgetedCosineLR(torch.optim.SGD([param], lr=0.1), 1000, 0)
        self.hooks = list(hooks)
        for hook in self.hooks:
            hook.trainer = self

    def elapsed_s(self) -> float:
        return self.now

    def request_stop(self, reason: str) -> None:
        self.stop_reason = self.stop_reason or reason

    def run(self, step_seconds) -> None:
        for hook in self.hooks:
            hook.before_train()
        for seconds in step_seconds:
            if self.stop_reason:
                break
            self.now += seconds
            self.step += 1
            for hook in self.hooks:
                hook.after_step()


class Reserve(HookBase):
    end_reserve_s = 3.0  # what a final checkpoint would take


def test_training_stops_when_the_next_step_and_the_reserves_would_pass_the_budget():
    budget = TimeBudget(20.0)
    trainer = ClockedTrainer([budget, Reserve()])
    trainer.run([1.0] * 100)
    # after step 16 (16 s), 16 + 1 + 3 >= 20: the 17th step would leave no time for the reserve
    assert trainer.step == 16 and trainer.stop_reason == STOP_TIME_BUDGET
    assert trainer.time_budget_s == 20.0


def test_one_slow_step_does_not_stop_the_training_early():
    """The next step is predicted by the median of the last five: an evaluation's long step
    is not taken for the new pace."""
    trainer = ClockedTrainer([TimeBudget(30.0)])
    trainer.run([1.0, 1.0, 1.0, 12.0, 1.0, 1.0] + [1.0] * 50)
    # 17 one-second steps and the slow one: 29 s; taken for the pace, it would stop at step 7
    assert trainer.step == 18 and trainer.now == 29.0


def test_the_schedule_is_fitted_to_the_steps_the_budget_holds():
    budget = TimeBudget(100.0, refit_every=10)
    trainer = ClockedTrainer([budget])
    trainer.run([0.5] * 10)  # refitted after step 10: 10 + 95 s / 0.5 s a step
    assert budget.total_steps_estimate == 200 and trainer.scheduler.total_steps == 200


def test_the_schedule_still_ends_with_the_budget_when_steps_slow_down_mid_run():
    """Half-way through the budget another process takes the CPU and the steps take 4x as
    long: the cosine is re-fitted to the slower pace, so training still ends near its end."""
    trainer = ClockedTrainer([TimeBudget(30.0)])
    trainer.run([0.5] * 30 + [2.0] * 100)
    assert trainer.stop_reason == STOP_TIME_BUDGET and trainer.step == 37
    assert trainer.scheduler.factor(trainer.step) < 0.05


def test_a_step_cap_below_the_budget_wins():
    budget = TimeBudget(100.0)
    trainer = ClockedTrainer([budget], max_epochs=1, steps_per_epoch=40)
    trainer.run([0.5] * 3)
    assert budget.total_steps_estimate == 40 and trainer.scheduler.total_steps == 40


def test_group_score_averages_the_classes_that_have_a_value():
    per_class = {"apple": 0.8, "lime": 0.6, "pear": math.nan}
    assert group_score(per_class, ["apple", "lime", "pear", "kiwi"]) == 0.7
    assert math.isnan(group_score(per_class, ["pear"]))


class GrowingReserve(HookBase):
    """A reserve that grows mid-run, as the busy-machine reserve does when a neighbour starts."""

    def __init__(self, from_step: int, seconds: float) -> None:
        self.from_step, self.seconds = from_step, seconds

    def after_step(self) -> None:
        self.end_reserve_s = self.seconds if self.trainer.step >= self.from_step else 0.0


def test_a_reserve_that_grows_mid_run_ends_the_training_and_its_schedule_earlier():
    """The hook's reserve is read after the time budget's own step (registration order), so the
    stop comes one step after the reserve grew, and the cosine is re-fitted to the shorter run."""
    trainer = ClockedTrainer([TimeBudget(40.0), GrowingReserve(from_step=10, seconds=10.0)])
    trainer.run([1.0] * 100)
    # without the reserve: 39 steps; with 10 s kept from step 10: 40 - 10 - 1 -> 29
    assert trainer.stop_reason == STOP_TIME_BUDGET and trainer.step == 29
    assert trainer.scheduler.factor(trainer.step) < 0.05


def test_a_reserve_handed_back_mid_run_lengthens_the_training_and_its_schedule():
    """A negative reserve (time the split had kept for nothing) is time the training gets."""
    trainer = ClockedTrainer([TimeBudget(40.0), GrowingReserve(from_step=10, seconds=-6.0)])
    trainer.run([1.0] * 100)
    # without it: 39 steps; with 6 s handed back from step 10: 40 + 6 - 1 -> 45
    assert trainer.stop_reason == STOP_TIME_BUDGET and trainer.step == 45
    assert trainer.scheduler.factor(trainer.step) < 0.05
