"""The journal of a data change in progress: what :class:`ml.dataset.versioning.DataRepo` needs
to put ``data/`` back as it was when a change fails or its process is killed.

Before a change touches ``data/``, :meth:`ChangeJournal.begin` writes ``journal.json`` in the
workspace's state folder: the old version, the old ``data.dvc`` and ``.gitignore`` texts, a
listing of every file under ``data/`` (size, mtime) and of its folders, and backups of
``manifest.csv`` and ``classes.json`` in ``journal.d/``. :meth:`ChangeJournal.rollback` undoes
the change from it; the journal is dropped once the change is complete or undone.
"""

from __future__ import annotations

import json
import os
import shutil
from collections.abc import Callable
from pathlib import Path
from typing import Any

from ml.dataset.classes import utc_now
from ml.dataset.fsutil import atomic_copy, atomic_write_text
from ml.dataset.gitdvc import DataRepoError, GitDvc, version_of
from ml.dataset.schema import CLASSES_FILE, MANIFEST_FILE
from ml.workspace import Workspace

JOURNAL_FILE = "journal.json"
JOURNAL_BACKUPS = "journal.d"
_BACKED_UP = (MANIFEST_FILE, CLASSES_FILE)


def listing(folder: Path) -> tuple[dict[str, list[int]], list[str]]:
    """rel path -> [size, mtime_ns] for every file under ``folder``, and its sub-folders."""
    files: dict[str, list[int]] = {}
    dirs: list[str] = []
    if not folder.is_dir():
        return files, dirs
    for top, subdirs, names in os.walk(folder):
        rel_top = Path(top).relative_to(folder)
        dirs += [(rel_top / d).as_posix() for d in subdirs]
        for name in names:
            st = os.stat(os.path.join(top, name))
            files[(rel_top / name).as_posix()] = [st.st_size, st.st_mtime_ns]
    return files, dirs


class ChangeJournal:
    """The journal file of ``ws`` and its backups; ``tools`` runs the git steps of a rollback."""

    def __init__(self, ws: Workspace, tools: GitDvc) -> None:
        self.ws = ws
        self.tools = tools

    @property
    def file(self) -> Path:
        return self.ws.state_dir / JOURNAL_FILE

    @property
    def backup_dir(self) -> Path:
        return self.ws.state_dir / JOURNAL_BACKUPS

    def begin(self, reason: str, what: dict[str, Any]) -> dict[str, Any]:
        """Write the journal of a change about to start (``phase: applying``); return it."""
        shutil.rmtree(self.backup_dir, ignore_errors=True)
        self.backup_dir.mkdir(parents=True)
        backups = []
        for name in _BACKED_UP:
            if (self.ws.data_dir / name).is_file():
                atomic_copy(self.ws.data_dir / name, self.backup_dir / name)
                backups.append(name)
        files, dirs = listing(self.ws.data_dir)
        old_text = self.ws.data_dvc.read_text(encoding="utf-8") if self.ws.data_dvc.exists() \
            else None
        gitignore = self.ws.root / ".gitignore"
        journal = {
            "reason": reason, "pid": os.getpid(), "started_at": utc_now(), "change": what,
            "phase": "applying", "old_version": version_of(old_text), "new_version": None,
            "old_data_dvc": old_text,
            "old_gitignore": gitignore.read_text(encoding="utf-8") if gitignore.exists() else None,
            "backups": backups, "files": files, "dirs": dirs,
        }
        self._write(journal)
        return journal

    def read(self) -> dict[str, Any] | None:
        """The journal left by a change in progress or interrupted; None when there is none."""
        if not self.file.exists():
            return None
        try:
            return json.loads(self.file.read_text(encoding="utf-8"))
        except (OSError, ValueError) as err:
            raise DataRepoError(f"{self.file}: unreadable journal ({err}); inspect it, "
                                "then delete it to continue") from None

    def mark_versioned(self, version: str | None) -> None:
        """``data.dvc`` holds the new ``version`` (``phase: versioned``): the journal of the
        change in progress, rewritten."""
        journal = self.read()
        if journal is None:
            raise DataRepoError(f"{self.file}: no change in progress to mark versioned")
        journal.update(phase="versioned", new_version=version)
        self._write(journal)

    def drop(self) -> None:
        self.file.unlink(missing_ok=True)
        shutil.rmtree(self.backup_dir, ignore_errors=True)

    def _write(self, journal: dict[str, Any]) -> None:
        atomic_write_text(self.file, json.dumps(journal))

    def rollback(self, journal: dict[str, Any], restore: Callable[[str], None]) -> None:
        """Put ``data/``, ``data.dvc`` and ``.gitignore`` back as ``journal`` found them: new
        files deleted, the backed-up files copied back, and, when a file it listed changed,
        ``restore(old version)`` (a DVC checkout); git's index reset for both files."""
        data = self.ws.data_dir
        old_text = journal["old_data_dvc"]
        if old_text is None:
            self.ws.data_dvc.unlink(missing_ok=True)
        elif not self.ws.data_dvc.exists() or self.ws.data_dvc.read_text("utf-8") != old_text:
            atomic_write_text(self.ws.data_dvc, old_text)
        gitignore = self.ws.root / ".gitignore"
        if journal["old_gitignore"] is not None and (
                not gitignore.exists() or gitignore.read_text("utf-8") != journal["old_gitignore"]):
            atomic_write_text(gitignore, journal["old_gitignore"])

        before: dict[str, list[int]] = journal["files"]
        now, dirs = listing(data)
        for rel in now.keys() - before.keys():
            (data / rel).unlink()
        for name in journal["backups"]:
            if (self.backup_dir / name).is_file():
                atomic_copy(self.backup_dir / name, data / name)
        now, _ = listing(data)
        if any(now.get(rel) != meta for rel, meta in before.items()) and old_text is not None:
            restore(str(journal["old_version"]))
        for rel in sorted(set(dirs) - set(journal["dirs"]), key=len, reverse=True):
            try:
                (data / rel).rmdir()
            except OSError:
                pass
        if self.tools.has_head():
            self.tools.git("reset", "-q", "--", "data.dvc", ".gitignore")
        else:
            self.tools.git("rm", "-q", "--cached", "--ignore-unmatch", "--", "data.dvc")
