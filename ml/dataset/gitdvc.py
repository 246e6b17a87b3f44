"""The git and DVC commands of one workspace, run for :class:`ml.dataset.versioning.DataRepo`.

Git and most DVC work is done by subprocess (``dvc --wait-for-lock ...`` from this interpreter's
venv, else ``dvc`` on PATH), with output captured and turned into one-line errors. The DVC steps
every registration takes, ``dvc status``, ``dvc add data`` and ``dvc push``, go through DVC's
Python API in this process instead (:meth:`GitDvc.dvc_api`): each CLI start-up costs 1.4-1.8 s on
a 2-core CPU, and a long-lived process (the warm registration worker) imports DVC only once
(then 0.1-0.3 s a step).
"""

from __future__ import annotations

import configparser
import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import yaml

from ml.redact import redact


class DataRepoError(RuntimeError):
    """A git/DVC step failed, the workspace is not set up, or a version is unknown."""


def one_line(text: str) -> str:
    """The line of a command's output that says what went wrong (DVC's first ``ERROR:``)."""
    lines = [ln.strip() for ln in text.splitlines() if ln.strip()]
    errors = [ln.removeprefix("ERROR:").strip() for ln in lines if ln.startswith("ERROR:")]
    line = (errors or lines or ["no output"])[0] if errors else (lines or ["no output"])[-1]
    return line if len(line) <= 300 else line[:297] + "..."


def dvc_executable() -> str:
    beside = Path(sys.executable).parent / "dvc"
    found = str(beside) if beside.is_file() else shutil.which("dvc")
    if not found:
        raise DataRepoError("dvc is not installed (not beside the interpreter nor on PATH)")
    return found


def version_of(text: str | None) -> str | None:
    """The data version (``outs[0].md5``) a ``data.dvc`` text records; None for no text."""
    if not text:
        return None
    try:
        return str(yaml.safe_load(text)["outs"][0]["md5"])
    except (yaml.YAMLError, KeyError, IndexError, TypeError):
        raise DataRepoError("data.dvc is not a DVC file with outs[0].md5") from None


class GitDvc:
    """git and DVC in the workspace folder ``root``; every failure a one-line
    :class:`DataRepoError` (credentials in a remote URL redacted)."""

    def __init__(self, root: Path) -> None:
        self.root = root
        self._identity: list[str] | None = None

    def run(self, args: list[str], what: str) -> str:
        """``args`` run in ``root``; its stdout. ``what``: the command as the error names it."""
        env = {**os.environ, "DVC_NO_ANALYTICS": "1", "GIT_TERMINAL_PROMPT": "0"}
        try:
            done = subprocess.run(args, cwd=self.root, env=env, capture_output=True, text=True,
                                  check=True)
        except FileNotFoundError as err:
            raise DataRepoError(f"`{redact(what)}` failed: {err.filename} not found") from None
        except subprocess.CalledProcessError as err:
            # the command line and DVC's message may hold the remote URL with its credentials
            raise DataRepoError(f"`{redact(what)}` failed (exit {err.returncode}): "
                                f"{redact(one_line(err.stderr + err.stdout))}") from None
        return done.stdout

    def dvc(self, *args: str) -> str:
        return self.run([dvc_executable(), "--wait-for-lock", *args], "dvc " + " ".join(args))

    def dvc_api(self, what: str, step: Callable[[Any], Any]) -> Any:
        """``step(repo)`` on a :class:`dvc.repo.Repo` of the workspace, quiet and waiting for
        DVC's lock like ``dvc --wait-for-lock -q``, and what it returns; any failure becomes a
        one-line :class:`DataRepoError` naming ``what`` (the equivalent command line)."""
        import logging

        from dvc.logger import set_loggers_level
        from dvc.repo import Repo

        try:
            with set_loggers_level(logging.CRITICAL), Repo(str(self.root), _wait_for_lock=True) as repo:
                return step(repo)
        except Exception as err:  # noqa: BLE001 - DVC's errors, and the filesystem's under it
            raise DataRepoError(f"`{redact(what)}` failed ({type(err).__name__}): "
                                f"{redact(one_line(str(err)))}") from None

    def git(self, *args: str) -> str:
        return self.run(["git", *args], "git " + " ".join(args))

    def git_commit(self, message: str, paths: list[str]) -> bool:
        """Commit ``paths`` (only those) when they changed; True when a commit was made."""
        paths = [p for p in paths if (self.root / p).exists() or self.tracked(p)]
        if not self.git("status", "--porcelain", "--", *paths).strip():
            return False
        if self._identity is None:
            try:
                self.git("config", "user.email")
                self._identity = []
            except DataRepoError:
                self._identity = ["-c", "user.name=objreg", "-c", "user.email=objreg@localhost"]
        self.git("add", "--", *paths)
        self.run(["git", *self._identity, "commit", "-q", "--no-verify", "-m", message, "--",
                  *paths], f"git commit -m {message!r}")
        return True

    def tracked(self, path: str) -> bool:
        return bool(self.git("ls-files", "--", path).strip())

    def has_head(self) -> bool:
        try:
            self.git("rev-parse", "--verify", "-q", "HEAD")
            return True
        except DataRepoError:
            return False

    def head_version(self) -> str | None:
        """The data version ``data.dvc`` records at git's HEAD; None without one."""
        try:
            return version_of(self.git("show", "HEAD:data.dvc"))
        except DataRepoError:
            return None

    def dvc_config(self) -> configparser.ConfigParser:
        config = configparser.ConfigParser(interpolation=None)
        config.read([self.root / ".dvc" / "config", self.root / ".dvc" / "config.local"])
        return config

    def cache_dir(self) -> Path:
        configured = self.dvc_config().get("cache", "dir", fallback=None)
        if not configured:
            return self.root / ".dvc" / "cache"
        path = Path(configured).expanduser()
        return path if path.is_absolute() else (self.root / ".dvc" / path).resolve()

    def in_cache(self, version: str) -> bool:
        """Whether the cache holds the directory object and every file it lists."""
        objects = self.cache_dir() / "files" / "md5"
        listing = objects / version[:2] / version[2:]
        try:
            entries = json.loads(listing.read_text(encoding="utf-8"))
        except (OSError, ValueError):
            return False
        return all((objects / e["md5"][:2] / e["md5"][2:]).is_file() for e in entries)
