"""Manifest: typed round trip, one clear error per broken rule, atomic writes."""

from __future__ import annotations

import os

import numpy as np
import pandas as pd
import pytest

from ml.dataset.classes import ClassRegistry
from ml.dataset.manifest import (
    ManifestError,
    images_of,
    make_rows,
    read_manifest,
    rows_for_split,
    rows_frame,
    validate,
    write_manifest,
)
from ml.dataset.schema import COLUMNS

SHA_A, SHA_B, SHA_C = "a" * 64, "b" * 64, "c" * 64


def sample() -> pd.DataFrame:
    rows = make_rows("images/s1/a.jpg", SHA_A, 100, 80,
                     [{"class_name": "apple", "class_id": 1, "x1": 10, "y1": 5, "x2": 50, "y2": 40},
                      {"class_name": "lime", "class_id": 2, "x1": 60, "y1": 20, "x2": 100,
                       "y2": 80, "flags": "clipped"}],
                     split="train", session="s1", box_source="manual")
    rows += make_rows("images/s1/b.jpg", SHA_B, 100, 80, [], split="test", session="s1",
                      box_source="manual")
    rows += make_rows("images/s2/c.png", SHA_C, 30, 30,
                      [{"class_name": "mug", "role": "unknown", "x1": 1, "y1": 1, "x2": 29,
                        "y2": 29}], split="val", session="s2", box_source="sim")
    return rows_frame(rows)


def test_round_trip_keeps_types_and_values(tmp_path):
    df = validate(sample())
    path = tmp_path / "manifest.csv"
    write_manifest(df, path)
    back = read_manifest(path)
    assert list(back.columns) == list(COLUMNS)
    pd.testing.assert_frame_equal(back, df)
    assert back["width"].dtype == np.int64 and back["x1"].dtype == np.float64
    assert np.isnan(back.loc[2, "x1"]) and back.loc[2, "role"] == "background"
    assert back.loc[1, "flags"] == "clipped" and back.loc[2, "class_name"] == ""
    assert [p.name for p in tmp_path.iterdir()] == ["manifest.csv"]  # no temp file left


def test_missing_file_is_an_empty_manifest(tmp_path):
    df = read_manifest(tmp_path / "nope.csv")
    assert df.empty and list(df.columns) == list(COLUMNS)


def _set(col, value, row=0):
    def edit(df):
        df.loc[row, col] = value
        return df
    return edit


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (lambda df: df.drop(columns=["split"]), "missing column(s): split"),
        (lambda df: df.assign(extra=1), "unexpected column(s): extra"),
        (_set("role", "object"), "role 'object' is not one of known, unknown, background"),
        (_set("split", "dev"), "split 'dev' is not one of train, val, test"),
        (_set("x2", 101.0), "box (10.0, 5.0, 101.0, 40.0) is outside the 100x80 image"),
        (_set("y1", -1.0), "is outside the 100x80 image"),
        (_set("x2", 10.0), "x2 (10.0) <= x1 (10.0)"),
        (_set("y2", 2.0), "y2 (2.0) <= y1 (5.0)"),
        (_set("x2", np.nan), "x1, y1, x2, y2 must be all set or all empty"),
        (_set("class_name", ""), "a known row needs a class_name"),
        (_set("class_id", -1), "class_id -1 of a known row must be >= 1"),
        (_set("class_id", 3, row=2), "class_id must be -1 for role 'background'"),
        (_set("x1", 1.0, row=2), "x1, y1, x2, y2 must be all set or all empty"),
        (_set("sha256", "xyz"), "sha256 must be 64 lowercase hex digits"),
        (_set("image", "../a.jpg"), "image must be a relative POSIX path"),
        (_set("image", "/abs/a.jpg"), "image must be a relative POSIX path"),
        (_set("width", "wide"), "width 'wide' is not a number"),
        (_set("width", 2.5), "width 2.5 is not an integer"),
        (_set("split", "test"), "rows of this image disagree on split"),
        (_set("box_source", "guess"), "box_source 'guess' is not manual"),
        (_set("session", ""), "session is empty"),
    ],
)
def test_validation_names_the_problem(edit, message):
    df = sample().astype({"width": object, "split": object, "image": object})
    with pytest.raises(ManifestError) as err:
        validate(edit(df))
    assert message in str(err.value)
    assert "\n" not in str(err.value)


def test_error_points_at_the_row_and_image():
    df = sample()
    df.loc[1, "x2"] = 500.0
    with pytest.raises(ManifestError, match=r"^manifest: row 2 \(images/s1/a.jpg\): box"):
        validate(df)


def test_background_row_must_be_alone():
    df = sample()
    extra = df.iloc[[0]].assign(image="images/s1/b.jpg", sha256=SHA_B, split="test")
    with pytest.raises(ManifestError, match="background row must be its image's only row"):
        validate(pd.concat([df, extra], ignore_index=True))


def test_class_ids_checked_against_registry():
    classes = ClassRegistry()
    classes.add("apple")
    classes.add("lime")
    validate(sample(), classes)  # matches
    classes.retire("lime")
    validate(sample(), classes)  # retired classes still resolve
    wrong = sample()
    wrong.loc[0, "class_id"] = 2
    with pytest.raises(ManifestError, match="class 'apple' with id 2 does not match classes.json"):
        validate(wrong, classes)


def test_write_is_atomic_when_replace_fails(tmp_path, monkeypatch):
    path = tmp_path / "manifest.csv"
    write_manifest(sample(), path)
    before = path.read_bytes()
    monkeypatch.setattr(os, "replace", lambda *a: (_ for _ in ()).throw(OSError("disk gone")))
    with pytest.raises(OSError, match="disk gone"):
        write_manifest(sample().iloc[:1], path)
    assert path.read_bytes() == before
    assert [p.name for p in tmp_path.iterdir()] == ["manifest.csv"]


def test_invalid_frame_is_never_written(tmp_path):
    path = tmp_path / "manifest.csv"
    bad = sample()
    bad.loc[0, "role"] = "nope"
    with pytest.raises(ManifestError):
        write_manifest(bad, path)
    assert not path.exists()


def test_images_of_and_split_helpers():
    df = validate(sample())
    images = images_of(df).set_index("image")
    assert images.loc["images/s1/a.jpg", "n_boxes"] == 2
    assert images.loc["images/s1/b.jpg", "n_boxes"] == 0
    assert images.loc["images/s2/c.png", "n_boxes"] == 0  # unknown objects are not known boxes
    assert list(rows_for_split(df, "train")["image"]) == ["images/s1/a.jpg"] * 2
    with pytest.raises(ManifestError, match="split 'dev'"):
        rows_for_split(df, "dev")
