"""The promotion gates: the forgetting table, the learn gate and its unknown-object limit, the
version's one-line description."""

from __future__ import annotations

import pandas as pd
import pytest

from ml.config import RegistryParams
from ml.gates import forgetting_table, learn_description, learn_gate

GATES = RegistryParams(new_class_min_ap50=0.8, max_old_class_drop=0.05)


def test_forgetting_table_and_gates():
    table = forgetting_table({"apple": 0.90, "lime": 0.70, "kiwi": 0.95},
                             {"apple": 0.92, "lime": 0.80}, ["kiwi"], {"kiwi": 5})
    assert list(table["status"]) == ["old", "old", "new"]
    assert table.loc[table["class"] == "lime", "drop"].item() == pytest.approx(0.10)
    assert pd.isna(table.loc[table["class"] == "kiwi", "champion_ap50"]).item()
    verdict = learn_gate(table, GATES)
    assert not verdict.passed and len(verdict.reasons) == 1 and "lime" in verdict.reasons[0]
    ok = forgetting_table({"apple": 0.90, "kiwi": 0.85}, {"apple": 0.92}, ["kiwi"])
    assert learn_gate(ok, GATES).passed
    weak = forgetting_table({"apple": 0.92, "kiwi": 0.5}, {"apple": 0.92}, ["kiwi"])
    assert "new class kiwi" in learn_gate(weak, GATES).describe()


def test_learn_description_names_the_class_verdict_and_worst_drop():

    table = forgetting_table({"apple": 0.80, "cow": 0.70, "tomato": 0.97},
                             {"apple": 0.81, "cow": 0.825}, ["tomato"])
    line = learn_description(table, learn_gate(table, GATES), "3f2a9c01deadbeef.dir")
    assert line.startswith("added tomato: held back (old class cow: AP50 fell 0.125")
    assert "tomato AP50 0.97; worst old drop cow -12.5 points; data 3f2a9c01" in line
    kept = forgetting_table({"apple": 0.80, "tomato": 0.97}, {"apple": 0.81}, ["tomato"])
    assert learn_description(kept, learn_gate(kept, GATES), "ab").startswith("added tomato: promoted;")


def test_a_pass_that_most_resampled_gates_refuse_is_held_back():
    """Every bar met on the gate as drawn, but in only 20 % of its resampled draws: a pass by
    the luck of the sample (a false promotion of the first-try benchmark)."""
    ok = forgetting_table({"apple": 0.90, "kiwi": 0.95}, {"apple": 0.92}, ["kiwi"])
    lucky = learn_gate(ok, GATES, pass_share=0.2)
    assert not lucky.passed and lucky.certainty == pytest.approx(0.8)
    assert lucky.describe() == ("every bar met, but only in 20% of the resampled gates (at least "
                                "50% needed)")
    assert learn_gate(ok, GATES, pass_share=0.6).passed
    assert learn_gate(ok, RegistryParams(max_old_class_drop=0.05, min_pass_share=0.0),
                      pass_share=0.2).passed


def test_a_candidate_that_names_more_unknown_objects_is_held_back():
    ok = forgetting_table({"apple": 0.92, "kiwi": 0.95}, {"apple": 0.92}, ["kiwi"])
    assert learn_gate(ok, GATES, unknown_fp=(3, 5, 20)).passed  # +2 of 20 objects: 10 % allowed
    verdict = learn_gate(ok, GATES, unknown_fp=(3, 6, 20))
    assert not verdict.passed
    assert verdict.describe() == ("unknown objects: 6 false positives at score >= 0.8 on 20 "
                                  "(champion 3; allowed +2)")
    strict = RegistryParams(max_unknown_fp_increase=0)
    assert not learn_gate(ok, strict, unknown_fp=(0, 1, 20)).passed
    assert learn_gate(ok, strict, unknown_fp=(4, 1, 20)).passed  # fewer is always fine


@pytest.mark.parametrize(("limit", "objects", "allowed"), [(2, 50, 2.0), ("10%", 20, 2.0), ("0%", 9, 0.0)])
def test_unknown_fp_allowance_is_a_count_or_a_share(limit, objects, allowed):
    from ml.config import unknown_fp_allowance

    assert unknown_fp_allowance(limit, objects) == pytest.approx(allowed)


@pytest.mark.parametrize("bad", ["ten", "150%", -1])
def test_a_bad_unknown_fp_limit_is_refused(bad):
    with pytest.raises(ValueError, match="max_unknown_fp_increase"):
        RegistryParams(max_unknown_fp_increase=bad)


def test_a_new_class_that_fires_on_an_old_ones_objects_is_held_back_beyond_noise():
    table = forgetting_table({"cup": 0.99, "apple": 1.0}, {"cup": 0.99}, ["apple"])
    gates = RegistryParams(max_confused_share=0.1, gate_confidence=0.9)

    def pair(count, images=40):
        return [{"shown": "cup", "called": "apple", "images": images, "count": count,
                 "share": count / images}]

    held = learn_gate(table, gates, pass_share=1.0, confusions=pair(37))
    assert not held.passed and held.certainty == pytest.approx(1.0)
    assert held.describe().startswith("apple fires on 37 of 40 cup gate images (92%, at least ")
    assert learn_gate(table, gates, confusions=pair(5)).passed  # 12 %: within the gate's noise
    assert not learn_gate(table, gates, confusions=pair(10)).passed  # 25 %: not
    assert learn_gate(table, gates).passed  # AP50 alone saw nothing wrong
