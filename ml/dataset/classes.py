"""The class registry, ``data/classes.json``: class name <-> stable integer id.

Ids start at 1 (0 is the detector's background) and are handed out in order. A class keeps its
id forever: :meth:`ClassRegistry.retire` marks it retired (it stays in the file, its id is never
handed out again), and adding a retired name again re-activates it under its old id.

File format::

    {"next_id": 4,
     "classes": [{"id": 1, "name": "apple", "retired": false, "added_at": "2025-...Z"}, ...]}
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ml.dataset.fsutil import atomic_write_text


class ClassError(ValueError):
    """A duplicate, unknown or invalid class name, or an unreadable ``classes.json``."""


def utc_now() -> str:
    return datetime.now(UTC).strftime("%Y-%m-%dT%H:%M:%SZ")


def _check_name(name: object) -> str:
    if not isinstance(name, str) or not name.strip():
        raise ClassError(f"class name {name!r}: must be a non-empty string")
    if name != name.strip() or any(ch in name for ch in "\n\r\t;,"):
        raise ClassError(f"class name {name!r}: no surrounding spaces, tabs, newlines, ';' or ','")
    return name


@dataclass
class ClassEntry:
    id: int
    name: str
    retired: bool = False
    added_at: str = ""


@dataclass
class ClassRegistry:
    """Mutable in memory; persisted with :meth:`save` (atomically)."""

    entries: list[ClassEntry] = field(default_factory=list)
    next_id: int = 1

    # -- persistence -------------------------------------------------------------------------
    @classmethod
    def load(cls, path: Path) -> ClassRegistry:
        """Read ``path``; a missing file is an empty registry."""
        path = Path(path)
        if not path.exists():
            return cls()
        try:
            raw = json.loads(path.read_text(encoding="utf-8"))
            entries = [ClassEntry(**item) for item in raw["classes"]]
            registry = cls(entries=entries, next_id=int(raw["next_id"]))
        except (OSError, ValueError, KeyError, TypeError) as err:
            raise ClassError(f"{path}: not a valid class registry ({err})") from None
        registry._check(str(path))
        return registry

    def save(self, path: Path) -> None:
        self._check(str(path))
        atomic_write_text(Path(path), json.dumps(self.to_dict(), indent=2) + "\n")

    def to_dict(self) -> dict[str, Any]:
        return {"next_id": self.next_id, "classes": [vars(e).copy() for e in self.entries]}

    def _check(self, source: str) -> None:
        ids = [e.id for e in self.entries]
        names = [e.name for e in self.entries]
        if len(set(ids)) != len(ids) or len(set(names)) != len(names):
            raise ClassError(f"{source}: duplicate class id or name")
        if any(i < 1 for i in ids) or (ids and self.next_id <= max(ids)):
            raise ClassError(f"{source}: ids must be >= 1 and below next_id ({self.next_id})")
        for name in names:
            _check_name(name)

    # -- queries -----------------------------------------------------------------------------
    def _entry(self, name: str) -> ClassEntry | None:
        return next((e for e in self.entries if e.name == name), None)

    def active(self) -> dict[str, int]:
        """Active classes, name -> id, in id order."""
        return {e.name: e.id for e in sorted(self.entries, key=lambda e: e.id) if not e.retired}

    @property
    def names(self) -> list[str]:
        return list(self.active())

    def __contains__(self, name: object) -> bool:
        entry = self._entry(name) if isinstance(name, str) else None
        return entry is not None and not entry.retired

    def __len__(self) -> int:
        return len(self.active())

    def id_of(self, name: str) -> int:
        """The id of an active class; :class:`ClassError` naming the known classes otherwise."""
        entry = self._entry(name)
        if entry is None:
            known = ", ".join(self.names) or "none"
            raise ClassError(f"unknown class {name!r} (known: {known})")
        if entry.retired:
            raise ClassError(f"class {name!r} (id {entry.id}) is retired")
        return entry.id

    def name_of(self, class_id: int) -> str:
        """The name for an id, retired classes included (old manifests still resolve)."""
        entry = next((e for e in self.entries if e.id == class_id), None)
        if entry is None:
            raise ClassError(f"unknown class id {class_id}")
        return entry.name

    # -- changes -----------------------------------------------------------------------------
    def add(self, name: str, added_at: str | None = None) -> int:
        """Register a new class and return its id; a retired name gets its old id back.

        ``added_at`` (ISO-8601) defaults to now; a fixed value keeps generated data reproducible.
        """
        _check_name(name)
        entry = self._entry(name)
        if entry is not None and not entry.retired:
            raise ClassError(f"class {name!r} already exists (id {entry.id})")
        if entry is not None:
            entry.retired = False
            return entry.id
        entry = ClassEntry(id=self.next_id, name=name, added_at=added_at or utc_now())
        self.entries.append(entry)
        self.next_id += 1
        return entry.id

    def ensure(self, name: str) -> int:
        """The id of ``name``, adding it when it is new (or retired)."""
        return self.id_of(name) if name in self else self.add(name)

    def retire(self, name: str) -> int:
        """Retire an active class; its id is kept and never reused. Returns the id."""
        class_id = self.id_of(name)
        self._entry(name).retired = True  # type: ignore[union-attr]
        return class_id
