"""The images a registration is judged on, and those its detections sheet shows."""

from __future__ import annotations

import pandas as pd

from ml.learn import gate_images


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


def test_sheet_images_show_the_new_views_first_then_a_few_old():
    from ml.learn import sheet_images

    frame = pd.DataFrame({"image": ["a0", "a1", "k0", "k1", "k2"],
                          "class_name": ["apple", "apple", "kiwi", "kiwi", "kiwi"]})
    gate = ["a0", "k0", "a1", "k1", "k2"]
    assert sheet_images(frame, gate, ["kiwi"], new_n=2, old_n=1) == ["k0", "k1", "a0"]


def test_unknown_gate_images_are_the_unknown_only_pictures_of_any_split():
    from ml.learn import registration_gate_images
    from ml.learn.gate_selection import unknown_gate_images

    rows = [{"image": "a0", "sha256": "01", "role": "known", "class_name": "apple", "split": "test"},
            {"image": "m0", "sha256": "02", "role": "known", "class_name": "apple", "split": "test"},
            {"image": "m0", "sha256": "02", "role": "unknown", "class_name": "saw", "split": "test"},
            *({"image": f"u{i}", "sha256": f"9{i}", "role": "unknown", "class_name": "saw",
               "split": "train"} for i in range(3))]
    frame = pd.DataFrame(rows)
    assert unknown_gate_images(frame, 2) == ["u0", "u1"]  # m0 shows an apple too
    assert unknown_gate_images(frame, 0) == []
    assert registration_gate_images(frame, ["apple"], 2, unknown_images=1) == ["a0", "m0", "u0"]
