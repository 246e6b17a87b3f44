"""The one line a held-back registration ends with: it follows from what was measured."""

from __future__ import annotations

import pytest

from ml.learn.advice import advice_line


def _info(**overrides):
    info = {"label": "horse", "promoted": False, "time_budget_s": 45.0, "gate": "old class cow: ...",
            "table": [{"class": "cow", "status": "old", "candidate_ap50": 0.70, "drop": 0.2},
                      {"class": "horse", "status": "new", "candidate_ap50": 0.95, "drop": None}],
            "confusions": [], "ingest": {"accepted": 60, "quarantined": 0, "flagged": 0, "labelled": 58},
            "verdict": {"certainty": 0.97}}
    return {**info, **overrides}


def test_a_promoted_registration_gets_no_advice():
    assert advice_line(_info(promoted=True), 20, 0.8) is None


def test_a_confusion_says_what_it_looks_like():
    confused = [{"shown": "horse", "called": "cow", "images": 10, "share": 0.4},
                {"shown": "cup", "called": "horse", "images": 40, "share": 0.1}]
    assert advice_line(_info(confusions=confused), 20, 0.8) == \
        "looks like cow on 40% of its views: capture the parts that differ"
    other_way = [{"shown": "cow", "called": "horse", "images": 40, "share": 0.3}]
    assert advice_line(_info(confusions=other_way), 20, 0.8).startswith("horse is seen on 30% of the cow")


def test_few_views_for_a_weak_new_class_say_so():
    table = [{"class": "horse", "status": "new", "candidate_ap50": 0.4, "drop": None}]
    line = advice_line(_info(table=table, ingest={"accepted": 14, "quarantined": 46, "flagged": 2,
                                                  "labelled": 12}), 20, 0.8)
    assert line.startswith("new views too few: 12 of 58 accepted")


def test_a_busy_machine_says_so_before_what_the_short_training_left_unlearned():
    confused = [{"shown": "horse", "called": "cow", "images": 10, "share": 0.4}]
    busy = {"slowdown": 2.2, "steps": 6}
    assert advice_line(_info(confusions=confused, training=busy), 20, 0.8) == (
        "this computer was busy: other programs made the training 2.2x slower (6 steps): retry "
        "when it is free")
    quiet = {"slowdown": 1.0, "steps": 90}
    assert advice_line(_info(confusions=confused, training=quiet), 20, 0.8).startswith("looks like cow")


def test_unknowns_unsure_gates_and_short_training():
    assert "--role unknown" in advice_line(_info(gate="unknown objects: 6 false positives ..."), 20, 0.8)
    assert advice_line(_info(verdict={"certainty": 0.55}), 20, 0.8).startswith(
        "the gate is unsure (55% of its resampled gates agree): more test pictures of cow")
    assert advice_line(_info(), 20, 0.8) == "retry with --time-budget 90"


@pytest.mark.parametrize(("budget", "retry"), [(30.0, 60), (45.0, 90), (50.0, 105)])
def test_the_retry_budget_is_twice_rounded_up_to_15_s(budget, retry):
    assert advice_line(_info(time_budget_s=budget), 20, 0.8) == f"retry with --time-budget {retry}"


@pytest.mark.parametrize(("pass_share", "advice"), [
    (0.4, "the gate is unsure (60% of its resampled gates agree): more test pictures of apple"),
    (0.2, "retry with --time-budget 90"),
])
def test_a_lucky_pass_held_back_gets_advice_from_how_often_it_failed(pass_share, advice):
    """Held back by ``registry.min_pass_share``: every bar met on the gate as drawn. Near the
    line (40 % of the draws pass) more test pictures would settle it; a candidate that fails
    four draws in five was short of training."""
    from ml.config import RegistryParams
    from ml.gates import forgetting_table, learn_gate

    table = forgetting_table({"apple": 0.90, "kiwi": 0.95}, {"apple": 0.92}, ["kiwi"])
    verdict = learn_gate(table, RegistryParams(max_old_class_drop=0.05), pass_share=pass_share)
    assert not verdict.passed
    info = _info(label="kiwi", gate=verdict.describe(), table=table.to_dict("records"),
                 verdict={"certainty": verdict.certainty})
    assert advice_line(info, 20, 0.8).startswith(advice)
