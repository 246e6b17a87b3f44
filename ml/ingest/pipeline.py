"""``ingest_captures``: a capture session's files -> a clean staged session + a quarantine.

Staged session ``<staging>/<session_id>/`` (the layout of :func:`ml.sim.capture_session`, so
the labelers read it directly)::

    front/front_000.jpg ...   accepted views, re-encoded (JPEG sources: JPEG q95, others PNG),
    back/back_000.png ...     upright, 3-channel 8-bit, no metadata; ``NNN`` = capture order
    empty.png                 the empty work area, when the session has a good one
    poses.csv                 file (staged), source, side + the robot's pose columns, if given
    accepted.csv              :data:`ACCEPTED_COLUMNS` (+ pose columns), one row per view

Quarantine ``<quarantine>/<session_id>/``, only when something was refused: a copy of each bad
file that could be read (``NNN_<safe name>``) and ``reasons.csv`` (:data:`QUARANTINE_COLUMNS`).
The captures folder is only ever read. The staged folder appears whole (written beside and
renamed) or not at all; on :class:`IngestError` it is not there, the quarantine is kept.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import pandas as pd

from ml.config import IngestParams
from ml.dataset.fsutil import atomic_copy, atomic_write_bytes, atomic_write_text
from ml.faults import failpoint
from ml.ingest.checks import BadImage, Decoded, decode, judge, measure, work_copy
from ml.ingest.collect import Capture, Collected, collect_captures
from ml.ingest.dedup import DuplicateIndex, fingerprint
from ml.ingest.errors import IngestError
from ml.ingest.label import check_session_id, slug
from ml.ingest.poses import attach_poses, read_poses

ProgressFn = Callable[[int, int], None]
ACCEPTED_COLUMNS: tuple[str, ...] = (
    "file", "path", "name", "source", "side", "width", "height", "sha256", "bytes", "format", "mode",
    "exif_rotated", "contrast", "brightness", "sharpness", "phash",
)
QUARANTINE_COLUMNS: tuple[str, ...] = ("file", "reason", "check", "side", "source", "copy")


@dataclass
class IngestResult:
    """The outcome of :func:`ingest_captures`.

    ``accepted``: one row per staged view (:data:`ACCEPTED_COLUMNS`: ``file`` relative to
    ``staging``, ``path`` absolute, ``name`` the original file relative to the session root,
    ``source`` its path, ``sha256``/``bytes`` of the original file, ``width``/``height``
    after EXIF orientation, the measures, then the robot's pose columns when ``poses.csv``
    had the view). ``quarantined``: one row per refused file (:data:`QUARANTINE_COLUMNS`;
    ``file`` relative to the session root, ``copy`` the name in ``quarantine`` or "" when it
    was not copied). ``poses``: the robot's manifest as read.
    """

    session_id: str
    staging: Path
    quarantine: Path | None
    accepted: pd.DataFrame
    quarantined: pd.DataFrame
    empty_image: Path | None
    poses: pd.DataFrame | None
    ignored: list[str] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    seconds: float = 0.0

    @property
    def n_accepted(self) -> int:
        return len(self.accepted)

    @property
    def n_quarantined(self) -> int:
        return len(self.quarantined)

    @property
    def images(self) -> list[Path]:
        """The staged views, in capture order (front first)."""
        return [Path(p) for p in self.accepted["path"]]

    def summary(self) -> str:
        """One line: counts, the reasons, the time."""
        reasons = ", ".join(f"{n} {c}" for c, n in Counter(self.quarantined["check"]).most_common())
        return (f"ingest {self.session_id}: {self.n_accepted} accepted, {self.n_quarantined} "
                f"quarantined{f' ({reasons})' if reasons else ''} in {self.seconds:.2f} s")


@dataclass
class _Run:
    """Mutable state of one ingest."""

    params: IngestParams
    collected: Collected
    work_dir: Path
    quarantine: Path
    accepted: list[dict] = field(default_factory=list)
    refused: list[dict] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)
    dups: DuplicateIndex | None = None
    counters: Counter = field(default_factory=Counter)


def _read(capture: Capture, params: IngestParams) -> bytes:
    if capture.problem:
        raise BadImage("file", capture.problem)
    try:
        size = os.stat(capture.path).st_size
    except OSError as err:  # gone or unreadable since the folder was listed
        raise BadImage("file", f"cannot be read ({err.strerror})") from None
    if size > params.max_file_mb * 1e6:
        raise BadImage("file-size", f"{size / 1e6:.0f} MB is over ingest.max_file_mb {params.max_file_mb}")
    try:
        return capture.path.read_bytes()
    except OSError as err:
        raise BadImage("file", f"cannot be read ({err.strerror})") from None


def precheck_captures(front: str | Path, back: str | Path | None, params: IngestParams) -> int:
    """The checks that refuse a whole folder, cheap enough to run before a registration
    starts: the folders hold image files, and at least one of them decodes (the files are
    tried in order until one does: all of them only when none is good). Returns the number of
    candidate views; raises :class:`IngestError` naming the problem."""
    found = collect_captures(front, back, params.max_files)
    problems: list[str] = []
    for capture in found.captures:
        try:
            decode(_read(capture, params), params)
            return len(found.captures)
        except BadImage as err:
            problems.append(f"{capture.name}: {err}")
    raise IngestError(f"none of the {len(found.captures)} image files in {found.root} can be "
                      f"used (first: {problems[0]})")


def _quarantine(run: _Run, capture: Capture, err: BadImage, data: bytes | None) -> None:
    index = len(run.refused)
    copy = ""
    if data is not None or (err.check == "file-size"):
        copy = f"{index:03d}_{slug(Path(capture.name).name, 60) or 'file'}"
        target = run.quarantine / copy
        if data is not None:
            atomic_write_bytes(target, data)
        else:
            atomic_copy(capture.path, target)
    run.refused.append({"file": capture.name, "reason": str(err), "check": err.check,
                        "side": capture.side, "source": str(capture.path), "copy": copy})


def _stage(run: _Run, capture: Capture, decoded: Decoded, data: bytes, extra: dict) -> None:
    side = capture.side
    k = run.counters[side]
    run.counters[side] += 1
    ext = ".jpg" if decoded.format in ("JPEG", "MPO") else ".png"
    file = f"{side}/{side}_{k:03d}{ext}"
    params = [cv2.IMWRITE_JPEG_QUALITY, 95] if ext == ".jpg" else [cv2.IMWRITE_PNG_COMPRESSION, 1]
    ok, buf = cv2.imencode(ext, decoded.bgr, params)
    if not ok:  # pragma: no cover - encoding a valid uint8 BGR image does not fail
        raise BadImage("encode", f"could not be re-encoded as {ext}")
    (run.work_dir / file).parent.mkdir(parents=True, exist_ok=True)
    (run.work_dir / file).write_bytes(buf.tobytes())
    h, w = decoded.bgr.shape[:2]
    run.accepted.append({"file": file, "source": str(capture.path), "name": capture.name, "side": side,
                         "width": w, "height": h, "bytes": len(data), "format": decoded.format,
                         "mode": decoded.mode, "exif_rotated": decoded.exif_rotated, **extra})


def _one(run: _Run, capture: Capture) -> None:
    """Check one view; stage it or quarantine it."""
    data = None
    try:
        data = _read(capture, run.params)
        if not data:
            raise BadImage("empty-file", "empty file (0 bytes)")
        decoded = decode(data, run.params)
        work = work_copy(decoded.bgr, run.params.work_side_px)
        quality = measure(work)
        judge(quality, run.params)
        fp = fingerprint(work, _sha256(data))
        duplicate = run.dups.find(fp)
        if duplicate:
            raise BadImage("duplicate", duplicate)
    except BadImage as err:
        _quarantine(run, capture, err, data)
        return
    run.dups.add(capture.name, fp)
    _stage(run, capture, decoded, data, {"sha256": fp.sha256, "contrast": round(quality.contrast, 2),
                                         "brightness": round(quality.brightness, 2),
                                         "sharpness": round(quality.sharpness, 2), "phash": fp.phash})


def _sha256(data: bytes) -> str:
    return hashlib.sha256(data).hexdigest()


def _empty_image(run: _Run, views: list[dict]) -> Path | None:
    """Stage the session's ``empty.png`` if it decodes and matches the views' size."""
    src = run.collected.empty_image
    if src is None:
        return None
    capture = Capture(src, Path(os.path.relpath(src, run.collected.root)).as_posix(), "empty")
    data = None
    try:
        data = _read(capture, run.params)
        decoded = decode(data, run.params)
        sizes = {(v["width"], v["height"]) for v in views}
        h, w = decoded.bgr.shape[:2]
        if sizes and (w, h) not in sizes:
            raise BadImage("empty-size", f"empty work area is {w} x {h}, the views are "
                           + ", ".join(f"{a} x {b}" for a, b in sorted(sizes)))
    except BadImage as err:
        _quarantine(run, capture, err, data)
        run.warnings.append(f"{capture.name}: {err} (labelling goes on without it)")
        return None
    ok, buf = cv2.imencode(".png", decoded.bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
    (run.work_dir / "empty.png").write_bytes(buf.tobytes())
    return run.work_dir / "empty.png"


def _too_few(run: _Run, total: int) -> IngestError:
    top = ", ".join(f"{n} {c}" for c, n in Counter(r["check"] for r in run.refused).most_common(4))
    where = f"; reasons in {run.quarantine / 'reasons.csv'}" if run.refused else ""
    return IngestError(f"only {len(run.accepted)} of {total} images are usable, ingest.min_images "
                       f"{run.params.min_images} needed ({top or 'none refused'}){where}")


def _write_quarantine(run: _Run) -> pd.DataFrame:
    frame = pd.DataFrame(run.refused, columns=list(QUARANTINE_COLUMNS))
    if run.refused:
        atomic_write_text(run.quarantine / "reasons.csv", frame.to_csv(index=False))
    return frame


def _prepare(staging: Path, quarantine: Path, session_id: str) -> tuple[Path, Path, Path]:
    session_id = check_session_id(session_id)
    final, q = Path(staging) / session_id, Path(quarantine) / session_id
    for path in (final, q):
        if os.path.lexists(path):
            raise IngestError(f"session id {session_id!r} is already used: {path} exists")
    work = Path(staging) / f".{session_id}.partial"
    shutil.rmtree(work, ignore_errors=True)  # left by a killed ingest of this session
    return final, q, work


def ingest_captures(
    front: str | Path,
    back: str | Path | None,
    staging: str | Path,
    quarantine: str | Path,
    params: IngestParams,
    session_id: str,
    progress: ProgressFn | None = None,
) -> IngestResult:
    """Validate and stage one capture session (module doc: layout of both outputs).

    ``front``: a side folder or a session root (``front/``, ``back/``, ``poses.csv``,
    ``empty.png``); ``back``: the flipped side's folder, if separate. ``staging`` and
    ``quarantine`` are the parent folders (``Workspace.staging_dir`` / ``quarantine_dir``);
    ``session_id`` names the subfolders and must be new. ``progress(done, total)`` per file.

    Raises :class:`IngestError` (one line) for a bad folder, a used session id, or fewer than
    ``params.min_images`` good views (with the counts and the top reasons).
    """
    t0 = time.perf_counter()
    final, q_dir, work = _prepare(Path(staging), Path(quarantine), session_id)
    collected = collect_captures(front, back, params.max_files)
    run = _Run(params, collected, work, q_dir, dups=DuplicateIndex(params.duplicate_max_distance,
                                                                   params.duplicate_max_diff))
    try:
        work.mkdir(parents=True)
        total = len(collected.captures)
        for done, capture in enumerate(collected.captures, 1):
            _one(run, capture)
            if done == total // 2:
                failpoint("ingest")
            if progress is not None:
                progress(done, total)
        empty = _empty_image(run, run.accepted)
        quarantined = _write_quarantine(run)
        if len(run.accepted) < params.min_images:
            raise _too_few(run, total)
        poses = read_poses(collected.poses_csv, run.warnings)
        accepted = _finish(run, poses)
        os.replace(work, final)
    except BaseException:
        shutil.rmtree(work, ignore_errors=True)
        raise
    return IngestResult(
        session_id=session_id, staging=final, quarantine=q_dir if run.refused else None,
        accepted=_rebase(accepted, final), quarantined=quarantined,
        empty_image=final / "empty.png" if empty is not None else None, poses=poses,
        ignored=collected.ignored, warnings=run.warnings, seconds=time.perf_counter() - t0,
    )


def _finish(run: _Run, poses: pd.DataFrame | None) -> pd.DataFrame:
    """The accepted frame (with poses), written as ``accepted.csv`` and ``poses.csv``."""
    frame = pd.DataFrame(run.accepted)
    frame["path"] = [str(run.work_dir / f) for f in frame["file"]]
    frame, pose_columns = attach_poses(frame, poses, run.warnings)
    frame = frame[[*ACCEPTED_COLUMNS, *pose_columns]]
    atomic_write_text(run.work_dir / "accepted.csv", frame.drop(columns="path").to_csv(index=False))
    if poses is not None:
        staged_poses = frame[["file", "source", "side", *pose_columns]]
        atomic_write_text(run.work_dir / "poses.csv", staged_poses.to_csv(index=False))
    return frame


def _rebase(frame: pd.DataFrame, final: Path) -> pd.DataFrame:
    frame = frame.copy()
    frame["path"] = [str(final / f) for f in frame["file"]]
    return frame


__all__ = ["ACCEPTED_COLUMNS", "QUARANTINE_COLUMNS", "IngestResult", "ingest_captures"]
