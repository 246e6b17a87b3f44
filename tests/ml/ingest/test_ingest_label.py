"""validate_label / session ids: every bad label is a one-line IngestError naming the problem."""

from __future__ import annotations

import pytest

from ml.dataset.classes import ClassRegistry
from ml.ingest import IngestError, check_session_id, new_session_id, slug, validate_label

EXISTING = ["apple", "lime"]

BAD = [
    ("", "is empty"),
    ("   ", "is empty"),
    (None, "is empty"),
    ("a/b", "path separator '/'"),
    ("a\\b", "path separator"),
    ("..", "'..'"),
    ("../../etc/passwd", "'..'"),
    ("x..y", "'..'"),
    ("kiwi\x00", "control character (U+0000"),
    ("ki\nwi", "control character (U+000A"),
    ("kiwi\x1b[31m", "control character (U+001B"),
    ("ki\u200bwi", "control character (U+200B"),
    ("kiwi;rm -rf ~", "shell metacharacter ';'"),
    ("$(reboot)", "shell metacharacter '$'"),
    ("`id`", "shell metacharacter '`'"),
    ("a|b", "shell metacharacter '|'"),
    ("a>b", "shell metacharacter '>'"),
    ("kiwi*", "shell metacharacter '*'"),
    ("a,b", "only letters, digits"),
    ("-rf", "must not start with"),
    (".hidden", "must not start with"),
    (" kiwi", "surrounding or double spaces"),
    ("red  apple", "surrounding or double spaces"),
    ("k" * 65, "65 characters long (at most 64)"),
    ("background", "reserved"),
    ("Unknown", "reserved"),
    ("apple", "already a class ('apple'); use --update"),
    ("LIME", "already a class ('lime')"),
]


@pytest.mark.parametrize(("label", "message"), BAD)
def test_bad_labels_are_refused_with_the_problem_named(label, message):
    with pytest.raises(IngestError) as err:
        validate_label(label, EXISTING)
    text = str(err.value)
    assert message in text and "\n" not in text and text.startswith("label ")


@pytest.mark.parametrize("label", ["kiwi", "red apple", "M8-bolt_2", "äpfel", "苹果", "v1.2", "c++"])
def test_good_labels_pass_unchanged(label):
    assert validate_label(label, EXISTING) == label


def test_labels_are_nfc_normalised():
    decomposed = "a\u0308pfel"  # a + combining diaeresis
    assert validate_label(decomposed, []) == "\u00e4pfel"


def test_update_adds_to_an_existing_class_and_needs_one():
    assert validate_label("Apple", EXISTING, update=True) == "apple"
    with pytest.raises(IngestError, match="not a class yet"):
        validate_label("kiwi", EXISTING, update=True)


def test_a_class_registry_is_accepted_as_existing(tmp_path):
    registry = ClassRegistry()
    registry.add("tomato")
    with pytest.raises(IngestError, match="already a class"):
        validate_label("tomato", registry)
    assert validate_label("kiwi", registry) == "kiwi"


def test_max_chars_comes_from_the_caller():
    with pytest.raises(IngestError, match="at most 4"):
        validate_label("kiwis", [], max_chars=4)


def test_session_ids_are_safe_folder_names():
    sid = new_session_id("äpfel/../x;y")
    assert check_session_id(sid) == sid and "/" not in sid and ".." not in sid
    assert new_session_id("苹果").startswith("object-")
    for bad in ("", "../x", "a/b", ".x", "a..b", "x" * 200, 5):
        with pytest.raises(IngestError, match="session id"):
            check_session_id(bad)
    assert slug("front 001 (copy)\n.jpg") == "front_001_copy_.jpg"
