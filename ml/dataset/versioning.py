"""The dataset registry: every change to ``data/`` is one locked, journalled, versioned step.

:class:`DataRepo` wraps a workspace's git + DVC. :meth:`DataRepo.commit_change` is the one way
``data/`` changes: under an exclusive file lock it writes a journal (old version, old
``data.dvc``, a listing of ``data/``, backups of ``manifest.csv``/``classes.json``), applies the
change, runs ``dvc add data``, ``dvc push`` (when a remote is set) and ``git commit`` (when
``workspace.git_commit_data``), then drops the journal. Any failure rolls ``data/`` and
``data.dvc`` back to the old version and raises :class:`DataChangeError` with one line; a journal
left by a killed process is rolled back the same way by :meth:`DataRepo.recover`, which every
change runs first.

Versions: the data version id is ``outs[0].md5`` of ``data.dvc`` exactly as DVC writes it,
e.g. ``"3f2a...9c.dir"`` (the ``.dir`` suffix included, so it equals what anyone reading
``data.dvc`` sees). Functions taking a version accept it with or without ``.dir``.

The git and DVC commands themselves are :class:`ml.dataset.gitdvc.GitDvc`'s; the journal and
the rollback it allows, :class:`ml.dataset.journal.ChangeJournal`'s.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from filelock import FileLock, Timeout

from ml.config import WorkspaceParams
from ml.dataset.change import DataChange, check_data_dir
from ml.dataset.classes import ClassRegistry
from ml.dataset.fsutil import atomic_write_text
from ml.dataset.gitdvc import DataRepoError, GitDvc, version_of
from ml.dataset.journal import ChangeJournal
from ml.dataset.manifest import empty_manifest, read_manifest, write_manifest
from ml.dataset.schema import CLASSES_FILE, IMAGES_DIR, MANIFEST_FILE
from ml.faults import failpoint
from ml.workspace import Workspace

__all__ = ["DataChangeError", "DataRepo", "DataRepoError", "DataStatus", "DataVersion",
           "Recovery", "Stage", "normalize_version"]

Recovery = Literal["kept", "rolled back"]  # what recover() did with an interrupted change
_DVCIGNORE = ("/.objreg/", "/.dvc-remote/", "/mlartifacts/", "/.prefect/", "/.venv/", "/runs/")

Stage = Callable[[Path], None]


class DataChangeError(DataRepoError):
    """A change failed and was rolled back (``data/`` and ``data.dvc`` are as before)."""


@dataclass(frozen=True)
class DataVersion:
    version: str  # data.dvc outs[0].md5, e.g. "3f2a...9c.dir"
    commit: str
    date: str  # ISO-8601 committer date
    message: str


@dataclass(frozen=True)
class DataStatus:
    clean: bool
    version: str | None
    changes: dict[str, str] = field(default_factory=dict)  # `dvc status` entries
    remote_changes: dict[str, str] = field(default_factory=dict)  # `dvc status -c`, if asked
    git_uncommitted: bool = False  # data.dvc differs from git HEAD
    pending_journal: bool = False  # an interrupted change awaits recover()

    def summary(self) -> str:
        if self.clean:
            return f"clean at {self.version}"
        parts = [f"{k}: {v}" for k, v in self.changes.items()]
        parts += [f"remote {k}: {v}" for k, v in self.remote_changes.items()]
        parts += ["data.dvc not committed to git"] if self.git_uncommitted else []
        if self.pending_journal:
            parts.append("a change is in progress or was interrupted (`objreg data recover`)")
        return f"dirty at {self.version}: " + "; ".join(parts)


def normalize_version(version: str) -> str:
    """``abc`` or ``abc.dir`` -> ``abc.dir`` (32 hex digits required)."""
    md5 = version.strip().removesuffix(".dir")
    if len(md5) != 32 or any(c not in "0123456789abcdef" for c in md5):
        raise DataRepoError(f"{version!r} is not a data version (32 hex digits, optional .dir)")
    return f"{md5}.dir"


class DataRepo:
    """git + DVC over one workspace's ``data/``. Cheap to build; touches nothing until called."""

    def __init__(self, ws: Workspace, params: WorkspaceParams,
                 lock_timeout_s: float | None = None) -> None:
        self.ws = ws
        self.params = params
        self.lock_timeout_s = (params.data_lock_timeout_s if lock_timeout_s is None
                               else lock_timeout_s)
        self.tools = GitDvc(ws.root)
        self.journal = ChangeJournal(ws, self.tools)

    @classmethod
    def open(cls, ws: Workspace) -> DataRepo:
        """A repo with the workspace's own ``params.yaml`` settings."""
        return cls(ws, ws.load_params().workspace)

    # -- paths -------------------------------------------------------------------------------
    @property
    def root(self) -> Path:
        return self.ws.root

    @property
    def journal_file(self) -> Path:
        return self.journal.file

    def remote_url(self) -> str | None:
        """The remote as given to ``dvc remote add``: a URL, or a folder (relative to the
        workspace when inside it, so a moved or copied workspace keeps its remote)."""
        remote = self.params.dvc_remote.strip()
        if not remote:
            return None
        if "://" in remote:
            return remote
        folder = self.ws.resolve(remote).resolve()
        try:
            return folder.relative_to(self.root.resolve()).as_posix()
        except ValueError:
            return str(folder)

    # -- set-up ------------------------------------------------------------------------------
    def init(self) -> str:
        """Set the workspace up (idempotent) and return the current data version.

        ``git init`` when the workspace root has no ``.git``, ``dvc init`` when it has no
        ``.dvc/``, offline-friendly DVC settings, the remote from params as default, the
        ``data/`` layout, and a first data version ("data: init") when none exists yet.
        """
        self.root.mkdir(parents=True, exist_ok=True)
        self.ws.state_dir.mkdir(parents=True, exist_ok=True)
        if not (self.root / ".git").exists():
            self.tools.git("init", "-q")
        if not (self.root / ".dvc").is_dir():
            self.tools.dvc("init", "-q")
        config = self.tools.dvc_config()
        for key in ("analytics", "check_update", "autostage"):
            if config.get("core", key, fallback=None) != "false":
                self.tools.dvc("config", f"core.{key}", "false")
        url, name = self.remote_url(), self.params.dvc_remote_name
        section = f"'remote \"{name}\"'"
        if url and (config.get(section, "url", fallback=None) != url
                    or config.get("core", "remote", fallback=None) != name):
            self.tools.dvc("remote", "add", "-d", "-f", name, url)
        keyfile = self.params.dvc_remote_keyfile
        if url and keyfile and config.get(section, "keyfile", fallback=None) != keyfile:
            self.tools.dvc("remote", "modify", "--local", name, "keyfile", keyfile)  # not in git
        self._ensure_lines(self.root / ".dvcignore", _DVCIGNORE)
        ignore = ["/.objreg/"]
        if url and "://" not in url and not Path(url).is_absolute():
            ignore.append(f"/{url.rstrip('/')}/")
        self._ensure_lines(self.root / ".gitignore", ignore)
        setup = [".dvc/config", ".dvc/.gitignore", ".dvcignore", ".gitignore", "params.yaml"]
        self.tools.git_commit("objreg: set up DVC", setup)
        self.recover()
        if self.current_version() is None:
            return self.commit_change("init", _write_layout)
        return str(self.current_version())

    @staticmethod
    def _ensure_lines(path: Path, lines: tuple[str, ...] | list[str]) -> None:
        text = path.read_text(encoding="utf-8") if path.exists() else ""
        have = set(text.splitlines())
        missing = [ln for ln in lines if ln not in have]
        if missing:
            sep = "" if not text or text.endswith("\n") else "\n"
            atomic_write_text(path, text + sep + "\n".join(missing) + "\n")

    def _require_setup(self) -> None:
        if not (self.root / ".dvc").is_dir() or not (self.root / ".git").exists():
            raise DataRepoError(f"{self.root}: not a data repo yet (run `objreg init`)")

    # -- reading -----------------------------------------------------------------------------
    def current_version(self) -> str | None:
        """``outs[0].md5`` of ``data.dvc`` (e.g. ``"3f2a...9c.dir"``), None before the first."""
        path = self.ws.data_dvc
        return version_of(path.read_text(encoding="utf-8")) if path.exists() else None

    def manifest(self) -> Any:
        """The current manifest (validated against ``classes.json``)."""
        return read_manifest(self.ws.data_dir / MANIFEST_FILE, self.classes())

    def classes(self) -> ClassRegistry:
        return ClassRegistry.load(self.ws.data_dir / CLASSES_FILE)

    def status(self, cloud: bool = False) -> DataStatus:
        """``dvc status data.dvc`` (and ``-c`` against the remote with ``cloud``), whether
        ``data.dvc`` is committed to git, and whether an interrupted change is pending."""
        self._require_setup()
        version = self.current_version()
        pending = self.journal_file.exists()
        if version is None:
            return DataStatus(False, None, {"data.dvc": "missing"}, pending_journal=pending)
        changes: dict[str, str] = {}
        target = [str(self.ws.data_dvc)]
        local = self.tools.dvc_api("dvc status data.dvc", lambda repo: repo.status(targets=target))
        # one entry, keyed by data.dvc's path relative to this process's working directory
        for entry in [e for entries in local.values() for e in entries]:
            if isinstance(entry, dict):
                for kind, items in entry.items():
                    if isinstance(items, dict):
                        changes.update(items)
                    else:
                        changes[kind] = str(items)
            else:
                changes[str(entry)] = "changed"
        remote: dict[str, str] = {}
        if cloud and self.remote_url():
            remote = {k: str(v) for k, v in self.tools.dvc_api(
                "dvc status -c data.dvc", lambda repo: repo.status(targets=target, cloud=True)).items()}
        uncommitted = bool(self.tools.git("status", "--porcelain", "--", "data.dvc").strip())
        clean = not changes and not remote and not uncommitted and not pending
        return DataStatus(clean, version, changes, remote, uncommitted, pending)

    def require_untouched(self) -> None:
        """Raise :class:`DataRepoError` unless ``data/`` is exactly its recorded version
        (``dvc status``, 0.1 s once DVC is imported): a file edited, added or deleted behind
        objreg's back would otherwise be trained on, or versioned by the next change, unnoticed."""
        status = self.status()
        if not status.clean:
            version = status.version or "none"
            raise DataRepoError(
                f"data/ differs from its recorded version {version[:12]} ({status.summary()}): "
                f"restore it with `objreg data checkout {version}` (or commit the edit as a data "
                "change)")

    def history(self) -> list[DataVersion]:
        """Data versions from ``git log -- data.dvc``, newest first."""
        self._require_setup()
        if not self.tools.has_head():
            return []
        out = self.tools.git("log", "--format=%x1e%H%x1f%cI%x1f%s", "-p", "--unified=0",
                        "--no-color", "--", "data.dvc")
        versions = []
        for block in out.split("\x1e")[1:]:
            head, _, patch = block.partition("\n")
            commit, date, message = head.split("\x1f", 2)
            md5 = next((ln.split(":", 1)[1].strip() for ln in patch.splitlines()
                        if ln.startswith("+- md5:")), None)
            if md5:
                versions.append(DataVersion(md5, commit, date, message))
        return versions

    # -- the one way data/ changes -----------------------------------------------------------
    def commit_change(self, reason: str, change: DataChange | Stage) -> str:
        """Apply ``change`` to ``data/`` and version it; return the new data version.

        ``change`` is a :class:`DataChange` or a function given the ``data/`` folder (it must
        copy, never move, files it brings in). Afterwards the manifest must validate against
        ``classes.json`` and name only existing images. Then ``dvc add data``, ``dvc push``
        (remote set), ``git commit -m "data: <reason>"`` (``git_commit_data``). On any failure
        everything is rolled back and :class:`DataChangeError` raised.
        """
        reason = " ".join(reason.split()) or "change"
        if isinstance(change, DataChange):
            stage, what = change.apply, change.describe()
        else:
            stage, what = change, {"stage": getattr(change, "__qualname__", repr(change))}
        with self._transaction(reason, what):
            stage(self.ws.data_dir)
            failpoint("data-write")
            check_data_dir(self.ws.data_dir)
            self.tools.dvc_api("dvc add data", lambda repo: repo.add(str(self.root / "data")))
            version = self._finish(f"data: {reason}")
        return version

    def checkout(self, version: str) -> str:
        """Restore ``data/`` to an older ``version`` (pulled from the remote when the cache
        lacks it) and commit ``data.dvc`` ("data: checkout <version>"). The current version
        restores files edited, added or deleted behind objreg's back. Returns the version."""
        target = normalize_version(version)
        with self._transaction(f"checkout {target}", {"checkout": target}):
            if target == self.current_version():
                self._restore_from_dvc(target)  # a no-op when data/ is clean
                return target
            text = self._data_dvc_text(target)
            if not self.tools.in_cache(target):
                if not self.remote_url():
                    raise DataRepoError(f"unknown data version {target}: not in the DVC cache "
                                        "and no remote is set")
                atomic_write_text(self.ws.data_dvc, text)
                self.tools.dvc("fetch", "data.dvc")
                if not self.tools.in_cache(target):
                    raise DataRepoError(f"unknown data version {target}: neither in the DVC "
                                        f"cache nor on remote {self.params.dvc_remote_name!r}")
            atomic_write_text(self.ws.data_dvc, text)
            self.tools.dvc("checkout", "-q", "--force", "data.dvc")
            self._finish(f"data: checkout {target}")
        return target

    def recover(self) -> Recovery | None:
        """Settle a change a killed process left half done: ``"kept"`` when it had already been
        committed, ``"rolled back"`` otherwise; None when there was none."""
        self._require_setup()
        with self._lock():
            return self._recover_locked()

    # -- internals ---------------------------------------------------------------------------
    @contextmanager
    def _lock(self) -> Iterator[None]:
        self.ws.state_dir.mkdir(parents=True, exist_ok=True)
        lock = FileLock(str(self.ws.lock_file), timeout=self.lock_timeout_s)
        try:
            lock.acquire()
        except Timeout:
            raise DataRepoError(f"data/ is busy: another registration holds {self.ws.lock_file} "
                                f"(waited {self.lock_timeout_s:g} s)") from None
        try:
            yield
        finally:
            lock.release()

    @contextmanager
    def _transaction(self, reason: str, what: dict[str, Any]) -> Iterator[dict[str, Any]]:
        self._require_setup()
        with self._lock():
            self._recover_locked()
            journal = self.journal.begin(reason, what)
            try:
                yield journal
            except BaseException as err:
                try:
                    self._rollback(journal)
                    self.journal.drop()
                except Exception as second:
                    raise DataChangeError(
                        f"data change {reason!r} failed ({_brief(err)}) and rolling back failed "
                        f"too ({_brief(second)}); the journal is kept for recover()") from err
                if isinstance(err, Exception):
                    raise DataChangeError(f"data change {reason!r} rolled back: {_brief(err)}") \
                        from err
                raise
            self.journal.drop()

    def _finish(self, message: str) -> str:
        """After ``data.dvc`` holds the new version: push, commit; return the version."""
        version = self.current_version()
        self.journal.mark_versioned(version)
        failpoint("data-versioned")
        if self.remote_url():
            self._push()
        if self.params.git_commit_data:
            self.tools.git_commit(message, ["data.dvc", ".gitignore"])
        return str(version)

    def _push(self) -> None:
        """``dvc push``, retried with backoff (1, 2, 4 ... s): remotes are network services."""
        retries = self.params.service_retries
        for attempt in range(retries + 1):
            try:
                self.tools.dvc_api("dvc push data.dvc",
                                   lambda repo: repo.push(targets=[str(self.root / "data.dvc")]))
                return
            except DataRepoError as err:
                if attempt == retries:
                    raise DataRepoError(f"{err} (tried {retries + 1} times)") from None
                time.sleep(2 ** attempt)

    def _recover_locked(self) -> Recovery | None:
        journal = self.journal.read()
        if journal is None:
            self.journal.drop()  # backups a change left without its journal
            return None
        new, old = journal.get("new_version"), journal.get("old_version")
        if new and new != old and self.params.git_commit_data and self.tools.head_version() == new:
            self.journal.drop()  # killed after the commit: the change is complete
            return "kept"
        self._rollback(journal)
        self.journal.drop()
        return "rolled back"

    def _rollback(self, journal: dict[str, Any]) -> None:
        self.journal.rollback(journal, self._restore_from_dvc)

    def _restore_from_dvc(self, version: str) -> None:
        """``dvc checkout --force`` of ``data.dvc`` -- only once the cache holds the version,
        since DVC empties ``data/`` when a checkout finds nothing to restore."""
        if not self.tools.in_cache(version) and self.remote_url():
            self.tools.dvc("fetch", "data.dvc")
        if not self.tools.in_cache(version):
            raise DataRepoError(f"cannot restore data version {version}: not in the DVC cache "
                                "nor on the remote")
        self.tools.dvc("checkout", "-q", "--force", "data.dvc")

    def _data_dvc_text(self, version: str) -> str:
        """``data.dvc`` as it was committed for ``version``, else a minimal one."""
        for entry in self.history():
            if entry.version == version:
                return self.tools.git("show", f"{entry.commit}:data.dvc")
        return f"outs:\n- md5: {version}\n  hash: md5\n  path: data\n"


def _brief(err: BaseException) -> str:
    """The first line of an error; foreign error types keep their name in front."""
    first = (str(err).strip().splitlines() or [""])[0]
    if type(err).__module__.startswith("ml."):
        return first or type(err).__name__
    return f"{type(err).__name__}: {first}" if first else type(err).__name__


def _write_layout(data_dir: Path) -> None:
    """The empty dataset: ``images/``, an empty manifest and class registry."""
    (data_dir / IMAGES_DIR).mkdir(parents=True, exist_ok=True)
    if not (data_dir / CLASSES_FILE).exists():
        ClassRegistry().save(data_dir / CLASSES_FILE)
    if not (data_dir / MANIFEST_FILE).exists():
        write_manifest(empty_manifest(), data_dir / MANIFEST_FILE)
