"""The new object's label: what may be a class name, a path part and a run name at once."""

from __future__ import annotations

import re
import secrets
import unicodedata
from collections.abc import Iterable
from datetime import UTC, datetime

from ml.dataset.classes import ClassError, _check_name
from ml.ingest.errors import IngestError

MAX_LABEL_CHARS = 64
RESERVED_LABELS = frozenset({"background", "__background__", "unknown"})  # manifest roles
SHELL_METACHARACTERS = frozenset(";&|$`<>(){}[]*?!~#'\"")
_OTHER_ALLOWED = frozenset(" _-.+")
_SESSION_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]{0,127}")


def _refuse(label: str, problem: str) -> IngestError:
    return IngestError(f"label {label!r}: {problem}")


def _check_characters(label: str) -> None:
    for pos, ch in enumerate(label):
        if unicodedata.category(ch).startswith("C"):
            raise _refuse(label, f"contains a control character (U+{ord(ch):04X} at position {pos})")
        if ch in "/\\":
            raise _refuse(label, f"contains a path separator {ch!r}")
        if ch in SHELL_METACHARACTERS:
            raise _refuse(label, f"contains the shell metacharacter {ch!r}")
        if not (ch.isalnum() or ch in _OTHER_ALLOWED):
            raise _refuse(label, f"contains {ch!r}: only letters, digits, space and _ - . + are allowed")


def _check_shape(label: str, max_chars: int) -> None:
    if len(label) > max_chars:
        raise _refuse(label[:20] + "...", f"is {len(label)} characters long (at most {max_chars})")
    if ".." in label:
        raise _refuse(label, "contains '..'")
    if label[0] in ".-+" or label != label.strip() or "  " in label:
        raise _refuse(label, "must not start with '.', '-' or '+', nor hold surrounding or double spaces")
    if label.casefold() in RESERVED_LABELS:
        raise _refuse(label, "is reserved (a manifest role)")


def _existing_names(existing: Iterable[str] | object) -> list[str]:
    names = getattr(existing, "names", existing)  # a ClassRegistry, or names
    return [str(n) for n in names]  # type: ignore[union-attr]


def validate_label(label: object, existing: Iterable[str] | object = (), update: bool = False,
                   max_chars: int = MAX_LABEL_CHARS) -> str:
    """The new object's label, checked; returns it NFC-normalised (for ``update`` the existing
    class's own spelling).

    Allowed: letters and digits of any script, inner single spaces and ``_ - . +``, at most
    ``max_chars`` characters, not starting with ``. - +``, not a manifest role. ``existing`` is a
    :class:`~ml.dataset.classes.ClassRegistry` or its class names; a label equal to one of them
    (ignoring case) is refused unless ``update`` (add images to that class), and ``update``
    needs an existing class. Raises :class:`IngestError` (one line, naming the problem).
    """
    if not isinstance(label, str) or not label.strip():
        raise IngestError(f"label {label!r}: is empty")
    label = unicodedata.normalize("NFC", label)
    _check_shape(label, max_chars)
    _check_characters(label)
    try:
        _check_name(label)
    except ClassError as err:  # pragma: no cover - the checks above are stricter
        raise IngestError(str(err)) from None
    names = _existing_names(existing)
    same = next((n for n in names if n.casefold() == label.casefold()), None)
    if same is not None and not update:
        raise _refuse(label, f"is already a class ({same!r}); use --update to add images to it")
    if same is None and update:
        raise _refuse(label, "is not a class yet, so there is nothing to update (leave out --update)")
    return same if same is not None else label


def slug(text: str, max_chars: int = 40) -> str:
    """``text`` as a safe ASCII file-name part: [A-Za-z0-9._-], no leading dot; may be empty."""
    ascii_text = unicodedata.normalize("NFKD", text).encode("ascii", "ignore").decode("ascii")
    safe = re.sub(r"[^A-Za-z0-9._-]+", "_", ascii_text).strip("._-")
    return re.sub(r"\.{2,}", ".", safe)[:max_chars]


def new_session_id(label: str) -> str:
    """A fresh capture-session id: ``<label slug>-<UTC time>-<6 hex>`` (safe as a folder name)."""
    stamp = datetime.now(UTC).strftime("%Y%m%dT%H%M%SZ")
    return f"{slug(label) or 'object'}-{stamp}-{secrets.token_hex(3)}"


def check_session_id(session_id: object) -> str:
    """``session_id`` if it is a safe single folder name (``[A-Za-z0-9][A-Za-z0-9._-]{0,127}``)."""
    if not isinstance(session_id, str) or not _SESSION_ID.fullmatch(session_id) or ".." in session_id:
        raise IngestError(f"session id {session_id!r}: use 1-128 of A-Z a-z 0-9 . _ - (no '..')")
    return session_id
