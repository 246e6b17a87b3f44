"""A registration's second pass: what the first judgement found, trained against.

A second pass costs a second judgement as well as its training: on a CPU, at the default
budgets (45 s cold, 30 s warm), the judge alone takes about as long as the training, so there a
registration has one pass. Where the budget leaves the first pass more than
``learn.first_pass_min_s`` of training, ``learn.repair_share`` of what is beyond it is kept back
(:func:`second_pass_seconds`). When the first judgement refuses the candidate, or shows a new
class and an old one taken for each other on the gate, those seconds go to a second judgement
and, before it, a second pass of training from the first pass's weights, aimed at it:

- an old class that lost AP50 (*hurt*) has its replayed pictures listed
  ``learn.repair_repeats`` times an epoch;
- an old class confused with the new one (on ``learn.repair_confusion_share`` or more of the
  gate images showing either, one called the other): the same, so that its boxes are the new
  class's hard negatives, while the new views (negatives for it) keep their share;
- a new class under its bar gets ``learn.repair_new_share`` of each epoch instead of
  ``learn.new_share``.

Then the judge runs again on the same gate; the registration keeps the second pass's
candidate, and its summary both passes.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import pandas as pd

from ml.config import LearnParams, RegistryParams

# The second pass starts from weights the first pass annealed: half the learning rate, so its
# warm-up does not undo them.
REPAIR_LR_FACTOR = 0.5
REPAIR_MIN_TRAIN_S = 3.0  # fewer seconds left for the second pass: no second pass


def second_pass_seconds(train_s: float, judge_s: float, learn: LearnParams) -> float:
    """Of ``train_s`` training seconds, those kept back for a second pass (its training and its
    judgement, ``judge_s``): ``learn.repair_share`` of what is beyond ``learn.first_pass_min_s``,
    or 0 when that would leave the second pass under :data:`REPAIR_MIN_TRAIN_S` of training."""
    kept = learn.repair_share * max(0.0, train_s - learn.first_pass_min_s)
    return kept if kept - judge_s >= REPAIR_MIN_TRAIN_S else 0.0


@dataclass(frozen=True)
class RepairPlan:
    """What the second pass aims at."""

    hurt: tuple[str, ...]  # old classes that lost AP50 beyond the bar (or near it: see plan_repair)
    confused: tuple[str, ...]  # old classes taken for a new one, or the other way round
    weak: tuple[str, ...]  # new classes under their bar
    repeats: int  # how many times the hurt and confused classes' replay is listed an epoch
    new_share: float  # the new views' share of each epoch

    @property
    def focus(self) -> tuple[str, ...]:
        """The old classes replayed more."""
        return tuple(dict.fromkeys((*self.hurt, *self.confused)))

    def describe(self) -> str:
        parts = [f"{', '.join(self.hurt)} lost AP50" if self.hurt else "",
                 f"confused with {', '.join(self.confused)}" if self.confused else "",
                 f"{', '.join(self.weak)} under its bar" if self.weak else ""]
        return "; ".join(p for p in parts if p)

    def summary(self) -> dict[str, Any]:
        return {"hurt": list(self.hurt), "confused": list(self.confused), "weak": list(self.weak),
                "repeats": self.repeats, "new_share": self.new_share, "aim": self.describe()}


def plan_repair(table: pd.DataFrame, confusions: Sequence[dict[str, Any]], passed: bool,
                gates: RegistryParams, learn: LearnParams) -> RepairPlan | None:
    """The second pass for a first judgement's ``table`` (:data:`ml.gates.TABLE_COLUMNS`, with
    ``ci_low`` / ``ci_high`` when measured) and ``confusions`` (:func:`ml.learn.judge.confused_pairs`),
    or None when there is nothing to aim at (the gate passed and nothing is confused).

    An old class is *hurt* when its point drop exceeds ``max_old_class_drop``: the gate may
    still have let it through (its lower bound within the allowance), but in service it is what
    would be lost."""
    rows = table.to_dict("records")
    hurt = tuple(r["class"] for r in rows if r["status"] == "old" and r["drop"] is not None
                 and not pd.isna(r["drop"]) and r["drop"] > gates.max_old_class_drop)
    weak = tuple(r["class"] for r in rows if r["status"] == "new"
                 and r["candidate_ap50"] < gates.new_class_min_ap50)
    new = {r["class"] for r in rows if r["status"] == "new"}
    old = {r["class"] for r in rows if r["status"] == "old"}
    confused = tuple(dict.fromkeys(
        (c["called"] if c["shown"] in new else c["shown"]) for c in confusions
        if c["share"] >= learn.repair_confusion_share and {c["shown"], c["called"]} & old))
    if passed and not confused:
        return None
    if not (hurt or weak or confused):
        return None  # refused for the unknown objects alone: nothing to aim a pass at
    return RepairPlan(hurt, confused, weak, learn.repair_repeats,
                      learn.repair_new_share if weak else learn.new_share)
