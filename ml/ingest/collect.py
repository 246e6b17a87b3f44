"""Finding a capture session's files: the views of each side, ``poses.csv`` and ``empty.png``.

A captures folder is either a side folder (its images are the views of one side) or a session
root holding ``front/`` (and ``back/``), as :func:`ml.sim.capture_session` writes. Only the
folder's own entries are looked at: subfolders (ETH-80's ``masks/``) and files that are not
images by suffix are *ignored* (listed, never opened). ``poses.csv`` (the robot's manifest:
``file`` + pose columns) and ``empty.png`` (the empty work area) are looked for in the session
root, else the front folder, else the parent of a folder named ``front``.

Nothing is followed out of the folder: a symlink whose target lies outside it, a broken one,
and anything that is not a regular file get a *problem* (they are quarantined unread).
"""

from __future__ import annotations

import os
import re
import stat
from dataclasses import dataclass, field
from pathlib import Path

from ml.ingest.errors import IngestError

IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
POSES_FILE = "poses.csv"
EMPTY_FILE = "empty.png"
SIDES = ("front", "back")


@dataclass(frozen=True)
class Capture:
    """One candidate view: ``path`` as found, ``name`` relative to the session root (POSIX; what
    ``poses.csv`` names it), its ``side``, and a ``problem`` when it must not be opened."""

    path: Path
    name: str
    side: str
    problem: str | None = None


@dataclass
class Collected:
    """What a captures folder holds (see the module doc)."""

    root: Path
    captures: list[Capture] = field(default_factory=list)
    poses_csv: Path | None = None
    empty_image: Path | None = None
    ignored: list[str] = field(default_factory=list)


def _natural_key(name: str) -> list[object]:
    return [int(t) if t.isdigit() else t.casefold() for t in re.split(r"(\d+)", name)]


def _check_folder(folder: Path, what: str) -> Path:
    if not os.path.lexists(folder):
        raise IngestError(f"{what} folder {str(folder)!r}: does not exist")
    if not folder.is_dir():
        raise IngestError(f"{what} folder {str(folder)!r}: is not a folder")
    if not os.access(folder, os.R_OK | os.X_OK):
        raise IngestError(f"{what} folder {str(folder)!r}: cannot be read (permission denied)")
    return folder


def _entries(folder: Path, what: str, budget: int) -> list[os.DirEntry]:
    """The folder's entries; :class:`IngestError` past ``budget`` (stops listing early)."""
    out: list[os.DirEntry] = []
    try:
        with os.scandir(folder) as it:
            for entry in it:
                out.append(entry)
                if len(out) > budget:
                    raise IngestError(f"{what} folder {str(folder)!r}: holds more than the "
                                      f"{budget} files allowed (ingest.max_files); wrong folder?")
    except OSError as err:
        raise IngestError(f"{what} folder {str(folder)!r}: cannot be read ({err.strerror})") from None
    return sorted(out, key=lambda e: _natural_key(e.name))


def _symlink_problem(entry: os.DirEntry, folder: Path) -> str | None:
    target = os.path.realpath(entry.path)
    inside = os.path.realpath(folder)
    if os.path.commonpath([target, inside]) != inside:
        return f"symlink pointing outside the captures folder (-> {os.readlink(entry.path)})"
    if not os.path.exists(target):
        return f"broken symlink (-> {os.readlink(entry.path)})"
    return None


def _problem(entry: os.DirEntry, folder: Path) -> str | None:
    """Why ``entry`` must not be opened, or None."""
    if entry.is_symlink():
        problem = _symlink_problem(entry, folder)
        if problem:
            return problem
    try:
        mode = os.stat(entry.path).st_mode
    except OSError as err:
        return f"cannot be read ({err.strerror})"
    if not stat.S_ISREG(mode):
        return "not a regular file (a fifo, socket or device)"
    return None


def _scan_side(folder: Path, side: str, root: Path, budget: int, out: Collected) -> None:
    for entry in _entries(folder, side, budget):
        name = Path(os.path.relpath(entry.path, root)).as_posix()
        if entry.name in (POSES_FILE, EMPTY_FILE):  # the manifest / the empty work area
            if side == "back":
                out.ignored.append(name)
            continue
        is_dir = entry.is_dir(follow_symlinks=False) or (entry.is_symlink() and os.path.isdir(entry.path))
        if is_dir or Path(entry.name).suffix.lower() not in IMAGE_SUFFIXES:
            out.ignored.append(name + ("/" if is_dir else ""))
            continue
        out.captures.append(Capture(Path(entry.path), name, side, _problem(entry, folder)))


def _layout(front: Path, back: Path | None) -> tuple[Path, Path, Path | None]:
    """(session root, front folder, back folder or None)."""
    if (front / "front").is_dir():
        root = front
        if back is None and (root / "back").is_dir():
            back = root / "back"
        return root, _check_folder(root / "front", "front"), back
    if front.name == "front" and (back is None or back.parent == front.parent):
        return front.parent, front, back
    return front, front, back


def _extra(name: str, root: Path, front: Path) -> Path | None:
    for folder in dict.fromkeys((root, front)):
        path = folder / name
        if path.is_file() and not path.is_symlink():
            return path
    return None


def collect_captures(front: str | Path, back: str | Path | None, max_files: int) -> Collected:
    """The candidate views of ``front`` (and ``back``), in natural name order, front first.

    Raises :class:`IngestError` when a folder is missing, not a folder, unreadable, holds more
    than ``max_files`` entries (counted before anything is opened), or holds no image file.
    """
    front = _check_folder(Path(front), "captures")
    back = _check_folder(Path(back), "captures-back") if back is not None else None
    root, front_dir, back_dir = _layout(front, back)
    out = Collected(root=root)
    budget = max_files
    for side, folder in (("front", front_dir), ("back", back_dir)):
        if folder is None:
            continue
        before = len(out.captures) + len(out.ignored)
        _scan_side(_check_folder(folder, side), side, root, budget, out)
        budget -= len(out.captures) + len(out.ignored) - before
    if not out.captures:
        where = " or ".join(str(f) for f in (front_dir, back_dir) if f is not None)
        raise IngestError(f"captures folder {where!r}: holds no images ({', '.join(IMAGE_SUFFIXES)})"
                          + (f"; ignored: {', '.join(out.ignored[:5])}" if out.ignored else ""))
    out.poses_csv = _extra(POSES_FILE, root, front_dir)
    out.empty_image = _extra(EMPTY_FILE, root, front_dir)
    return out
