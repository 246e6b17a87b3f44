"""What a registration's second pass aims at, from its first judgement."""

from __future__ import annotations

from ml.config import LearnParams, RegistryParams
from ml.gates import forgetting_table
from ml.learn.repair import plan_repair

GATES = RegistryParams(max_old_class_drop=0.02, new_class_min_ap50=0.8)


def test_a_hurt_class_and_a_confusion_are_aimed_at_and_a_clean_pass_is_left_alone():
    table = forgetting_table({"cup": 0.90, "cow": 0.99, "horse": 0.95}, {"cup": 0.98, "cow": 0.99},
                             ["horse"])
    confused = [{"shown": "horse", "called": "cow", "images": 12, "share": 0.5},
                {"shown": "horse", "called": "cup", "images": 12, "share": 0.05}]
    plan = plan_repair(table, confused, passed=False, gates=GATES, learn=LearnParams())
    assert plan.hurt == ("cup",) and plan.confused == ("cow",) and plan.weak == ()
    assert plan.focus == ("cup", "cow") and plan.new_share == LearnParams().new_share
    assert "cup lost AP50" in plan.describe() and "confused with cow" in plan.describe()
    clean = forgetting_table({"cup": 0.98, "cow": 0.99, "horse": 0.95}, {"cup": 0.98, "cow": 0.99},
                             ["horse"])
    assert plan_repair(clean, [], passed=True, gates=GATES, learn=LearnParams()) is None
    # passed, but the new object is taken for an old class on the gate: a pass against it
    assert plan_repair(clean, confused, passed=True, gates=GATES, learn=LearnParams()).confused == ("cow",)


def test_a_weak_new_class_gets_more_of_each_epoch_and_unknowns_alone_get_no_pass():
    weak = forgetting_table({"cup": 0.98, "horse": 0.5}, {"cup": 0.98}, ["horse"])
    plan = plan_repair(weak, [], passed=False, gates=GATES, learn=LearnParams(repair_new_share=0.7))
    assert plan.weak == ("horse",) and plan.new_share == 0.7 and plan.focus == ()
    fine = forgetting_table({"cup": 0.98, "horse": 0.95}, {"cup": 0.98}, ["horse"])
    assert plan_repair(fine, [], passed=False, gates=GATES, learn=LearnParams()) is None
