"""Class registry: ids from 1, appended, never changed, never reused."""

from __future__ import annotations

import json

import pytest

from ml.dataset.classes import ClassError, ClassRegistry


def test_ids_start_at_one_and_append():
    reg = ClassRegistry()
    assert [reg.add(n) for n in ("apple", "tomato", "lime")] == [1, 2, 3]
    assert reg.active() == {"apple": 1, "tomato": 2, "lime": 3}


def test_ids_stable_across_retire_and_never_reused(tmp_path):
    path = tmp_path / "classes.json"
    reg = ClassRegistry()
    for name in ("apple", "tomato", "lime"):
        reg.add(name)
    assert reg.retire("tomato") == 2
    assert reg.add("pear") == 4  # 2 is not handed out again
    reg.save(path)

    back = ClassRegistry.load(path)
    assert back.active() == {"apple": 1, "lime": 3, "pear": 4}
    assert "tomato" not in back and back.name_of(2) == "tomato"
    assert back.add("banana") == 5
    assert back.add("tomato") == 2  # re-activated under its old id
    assert back.id_of("apple") == 1 and back.id_of("lime") == 3


def test_clear_errors():
    reg = ClassRegistry()
    reg.add("apple")
    with pytest.raises(ClassError, match=r"class 'apple' already exists \(id 1\)"):
        reg.add("apple")
    with pytest.raises(ClassError, match=r"unknown class 'kiwi' \(known: apple\)"):
        reg.id_of("kiwi")
    with pytest.raises(ClassError, match="unknown class 'kiwi'"):
        reg.retire("kiwi")
    reg.retire("apple")
    with pytest.raises(ClassError, match="is retired"):
        reg.id_of("apple")
    with pytest.raises(ClassError, match="unknown class id 7"):
        reg.name_of(7)
    for bad in ("", " apple", "a;b"):
        with pytest.raises(ClassError, match="class name"):
            reg.add(bad)


def test_ensure_adds_only_once():
    reg = ClassRegistry()
    assert reg.ensure("apple") == 1
    assert reg.ensure("apple") == 1
    assert len(reg) == 1


def test_corrupt_file_is_one_clear_error(tmp_path):
    path = tmp_path / "classes.json"
    path.write_text("{not json")
    with pytest.raises(ClassError, match="not a valid class registry"):
        ClassRegistry.load(path)
    path.write_text(json.dumps({"next_id": 2, "classes": [
        {"id": 1, "name": "a"}, {"id": 1, "name": "b"}]}))
    with pytest.raises(ClassError, match="duplicate class id or name"):
        ClassRegistry.load(path)
    path.write_text(json.dumps({"next_id": 1, "classes": [{"id": 1, "name": "a"}]}))
    with pytest.raises(ClassError, match="below next_id"):
        ClassRegistry.load(path)


def test_missing_file_is_empty(tmp_path):
    assert len(ClassRegistry.load(tmp_path / "classes.json")) == 0
