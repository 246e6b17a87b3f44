"""Gate images, the forgetting table, the learn gates, the budget split, the prediction cache."""

from __future__ import annotations

import pandas as pd
import pytest
import torch

from ml.config import RegistryParams
from ml.learn import BudgetError, forgetting_table, gate_images, learn_gate, training_seconds
from ml.learn.gates import PredictionCache

GATES = RegistryParams(new_class_min_ap50=0.8, max_old_class_drop=0.05)


def test_gate_images_bounded_per_class_and_stable():
    rows = [{"image": f"a{i}", "sha256": f"{i:02d}", "role": "known", "class_name": "apple",
             "split": "test"} for i in range(6)]
    rows += [{"image": "k0", "sha256": "99", "role": "known", "class_name": "kiwi", "split": "test"},
             {"image": "t0", "sha256": "00", "role": "known", "class_name": "apple", "split": "train"},
             {"image": "u0", "sha256": "50", "role": "unknown", "class_name": "saw", "split": "test"}]
    frame = pd.DataFrame(rows)
    chosen = gate_images(frame, ["apple", "kiwi"], per_class=2)
    assert chosen == ["a0", "a1", "k0", "u0"]  # lowest sha256 first; train rows never
    more = pd.concat([frame, pd.DataFrame([{"image": "a9", "sha256": "77", "role": "known",
                                            "class_name": "apple", "split": "test"}])])
    assert gate_images(more, ["apple", "kiwi"], per_class=2) == chosen  # adding data keeps it
    from ml.learn import registration_gate_images

    assert registration_gate_images(frame, ["apple", "kiwi"], max_images=5) == chosen  # 5 // 2 each
    one_each = registration_gate_images(frame, ["apple", "kiwi"], max_images=1)  # more classes than images
    assert set(frame[frame["image"].isin(one_each)]["class_name"]) >= {"apple", "kiwi"}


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


def test_training_seconds_leaves_room_for_judging():
    assert training_seconds(60, elapsed_s=10, eval_images=50, seconds_per_image=0.2,
                            reserve_s=10) == pytest.approx(30)
    with pytest.raises(BudgetError, match="raise --time-budget"):
        training_seconds(20, elapsed_s=10, eval_images=50, seconds_per_image=0.2, reserve_s=5)


def test_prediction_cache_round_trip(tmp_path):
    cache = PredictionCache(tmp_path, "det", "3")
    cache.store(["apple"], {"x.jpg": {"boxes": torch.tensor([[1.0, 2.0, 3.0, 4.0]]),
                                      "labels": torch.tensor([1]), "scores": torch.tensor([0.9])}})
    again = PredictionCache(tmp_path, "det", "3")
    got = again.lookup(["x.jpg", "y.jpg"], ["apple"])
    assert list(got) == ["x.jpg"] and got["x.jpg"]["boxes"].shape == (1, 4)
    assert again.lookup(["x.jpg"], ["apple", "kiwi"]) == {}  # other classes: not comparable


def test_learn_description_names_the_class_verdict_and_worst_drop():
    from ml.learn.gates import learn_description

    table = forgetting_table({"apple": 0.80, "cow": 0.70, "tomato": 0.97},
                             {"apple": 0.81, "cow": 0.825}, ["tomato"])
    line = learn_description(table, learn_gate(table, GATES), "3f2a9c01deadbeef.dir")
    assert line.startswith("added tomato: held back (old class cow: AP50 fell 0.125")
    assert "tomato AP50 0.97; worst old drop cow -12.5 points; data 3f2a9c01" in line
    kept = forgetting_table({"apple": 0.80, "tomato": 0.97}, {"apple": 0.81}, ["tomato"])
    assert learn_description(kept, learn_gate(kept, GATES), "ab").startswith("added tomato: promoted;")


def test_sheet_images_show_the_new_views_first_then_a_few_old():
    from ml.learn import sheet_images

    frame = pd.DataFrame({"image": ["a0", "a1", "k0", "k1", "k2"],
                          "class_name": ["apple", "apple", "kiwi", "kiwi", "kiwi"]})
    gate = ["a0", "k0", "a1", "k1", "k2"]
    assert sheet_images(frame, gate, ["kiwi"], new_n=2, old_n=1) == ["k0", "k1", "a0"]


def test_unknown_gate_images_are_the_unknown_only_pictures_of_any_split():
    from ml.learn import registration_gate_images
    from ml.learn.gates import unknown_gate_images

    rows = [{"image": "a0", "sha256": "01", "role": "known", "class_name": "apple", "split": "test"},
            {"image": "m0", "sha256": "02", "role": "known", "class_name": "apple", "split": "test"},
            {"image": "m0", "sha256": "02", "role": "unknown", "class_name": "saw", "split": "test"},
            *({"image": f"u{i}", "sha256": f"9{i}", "role": "unknown", "class_name": "saw",
               "split": "train"} for i in range(3))]
    frame = pd.DataFrame(rows)
    assert unknown_gate_images(frame, 2) == ["u0", "u1"]  # m0 shows an apple too
    assert unknown_gate_images(frame, 0) == []
    assert registration_gate_images(frame, ["apple"], 2, unknown_images=1) == ["a0", "m0", "u0"]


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


def test_unknown_false_positives_are_counted_on_unknown_only_images():
    import numpy as np

    from ml.engine.data import ImageRecord
    from ml.learn.judge import unknown_fp_counts

    saw = np.array([[10, 10, 50, 50]], np.float32)
    records = [ImageRecord("u.jpg", np.zeros((0, 4), np.float32), np.zeros(0, np.int64), saw, "unknown"),
               ImageRecord("k.jpg", saw.copy(), np.array([1]), group="apple")]

    def preds(score):  # one "apple" on the saw (and on the apple picture)
        one = {"boxes": torch.tensor([[10.0, 10.0, 50.0, 50.0]]), "labels": torch.tensor([1]),
               "scores": torch.tensor([score])}
        return {"u.jpg": one, "k.jpg": one}

    assert unknown_fp_counts(records, preds(0.9), preds(0.5), 1, 0.5) == (0, 1, 1)
    assert unknown_fp_counts(records[1:], preds(0.9), preds(0.9), 1, 0.5) is None
