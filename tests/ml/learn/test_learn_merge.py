"""Held-out views, what a registration trains on, balanced repeats, the session's data change."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ml.dataset.schema import COLUMNS
from ml.engine.data import ImageRecord
from ml.engine.runner import repeat_records
from ml.learn import balance_repeats, holdout_views, training_manifest


def _rows(spec: list[tuple[str, str, str, str]]) -> pd.DataFrame:
    """(image, class_name, role, split) -> manifest rows with a box for known rows."""
    rows = []
    for image, name, role, split in spec:
        box = (1.0, 1.0, 9.0, 9.0) if role == "known" else (np.nan,) * 4
        rows.append(dict(zip(COLUMNS, [image, "", 10, 10, name, 0 if role == "known" else -1, role,
                                       *box, "sim", "", split, "s", ""], strict=True)))
    return pd.DataFrame(rows, columns=list(COLUMNS))


MANIFEST = _rows([
    ("a1", "apple", "known", "train"), ("a2", "apple", "known", "train"),
    ("s1", "apple", "known", "train"), ("s1", "lime", "known", "train"),  # a scene with two
    ("l1", "lime", "known", "train"), ("l2", "lime", "known", "test"),
    ("u1", "wrench", "unknown", "train"), ("b1", "", "background", "train"),
    ("k1", "kiwi", "known", "train"), ("k2", "kiwi", "known", "train"), ("k3", "kiwi", "known", "test"),
])


def test_holdout_views_are_spread_and_never_all():
    views = [f"v{i:02d}" for i in range(20)]
    held = holdout_views(views, 0.2)
    assert len(held) == 4
    positions = sorted(views.index(v) for v in held)
    assert all(b - a >= 4 for a, b in zip(positions, positions[1:], strict=False))  # spread out
    assert holdout_views(["a", "b"], 0.9) == {"b"}
    assert holdout_views(["a"], 0.5) == set()
    assert holdout_views(views, 0.0) == set()


def test_training_manifest_replay_modes():
    def images(frame):
        return set(frame["image"])

    assert images(training_manifest(MANIFEST, ["kiwi"], "all")) == {"a1", "a2", "s1", "l1", "u1", "b1",
                                                                    "k1", "k2"}
    memory = training_manifest(MANIFEST, ["kiwi"], "memory", ["a2", "s1"])
    assert images(memory) == {"a2", "s1", "u1", "b1", "k1", "k2"}
    assert len(memory[memory["image"] == "s1"]) == 2  # a replayed scene keeps all its boxes
    assert images(training_manifest(MANIFEST, ["kiwi"], "none")) == {"k1", "k2"}
    assert "l2" not in images(training_manifest(MANIFEST, ["kiwi"], "all"))  # test stays out
    with pytest.raises(ValueError, match="unknown replay"):
        training_manifest(MANIFEST, ["kiwi"], "some")


def test_balance_repeats_reaches_the_share():
    n = balance_repeats(n_new=24, n_other=100, new_share=0.5)
    assert n == 5 and 24 * n / (24 * n + 100) >= 0.5
    assert balance_repeats(n_new=100, n_other=10, new_share=0.5) == 1
    with pytest.raises(ValueError):
        balance_repeats(0, 10, 0.5)


def test_repeat_records_lists_a_group_n_times():
    def rec(name, group):
        return ImageRecord(name, np.zeros((0, 4), np.float32), np.zeros(0, np.int64),
                           np.zeros((0, 4), np.float32), group)

    out = repeat_records([rec("a", "apple"), rec("k", "kiwi")], {"kiwi": 3})
    assert [r.image for r in out] == ["a", "k", "k", "k"]
    with pytest.raises(ValueError, match="must be >= 1"):
        repeat_records([rec("k", "kiwi")], {"kiwi": 0})


def _labelled(staging, n, flagged=()):
    import cv2

    from ml.labeling import LabelResult

    out = []
    for i in range(n):
        side = "front" if i < n // 2 else "back"
        path = staging / side / f"{side}_{i:03d}.png"
        path.parent.mkdir(parents=True, exist_ok=True)
        cv2.imwrite(str(path), np.full((20, 30, 3), 200 + i, np.uint8))
        out.append(LabelResult(path, (2, 3, 12, 15), 0.9, flags=("several_objects",) if i in flagged else (),
                               width=30, height=20))
    return out


def test_session_change_stores_views_with_held_out_ones(tmp_path):
    from ml.learn.merge import session_change

    results = _labelled(tmp_path / "staging", 10)
    change, counts = session_change(results, "kiwi", "kiwi-1234abcd", "background", 0.2,
                                    tmp_path / "staging", new_class=True)
    assert counts == {"train": 8, "test": 2} and list(change.add_classes) == ["kiwi"]
    rows = change.add_rows
    assert set(rows["split"]) == {"train", "test"} and (rows["box_source"] == "auto:background").all()
    assert set(change.add_files) == set(rows["image"])
    assert all(p.startswith("images/kiwi-1234abcd/front/") or p.startswith("images/kiwi-1234abcd/back/")
               for p in change.add_files)
    update, _ = session_change(results, "kiwi", "s2", "background", 0.2, tmp_path / "staging",
                               new_class=False)
    assert list(update.add_classes) == []


def test_flagged_views_are_copied_to_the_quarantine_with_their_reason(tmp_path):
    from ml.learn.merge import quarantine_flagged

    results = _labelled(tmp_path / "staging", 4, flagged=(1,))
    csv = quarantine_flagged([results[1]], tmp_path / "q")
    again = quarantine_flagged([results[1]], tmp_path / "q")  # appends, never overwrites
    frame = pd.read_csv(again)
    assert csv == again and len(frame) == 2
    assert frame["reason"].iloc[0] == "label: several_objects"
    assert (tmp_path / "q" / frame["copy"].iloc[0]).is_file()
    assert results[1].image.is_file()  # copied, not moved
