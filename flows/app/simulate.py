"""``objreg sim``: write simulated base scenes or a capture session to a folder.

Plain functions, not flows: they only write files to a folder the user names (nothing in the
workspace changes), so there is nothing to orchestrate or track.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

from ml.config import SimParams
from ml.progress import progress_bar
from ml.sim import KNOWN_KINDS, UNKNOWN_KINDS, capture_session, render_base_scenes


def _check_kinds(kinds: list[str]) -> None:
    allowed = set(KNOWN_KINDS) | set(UNKNOWN_KINDS)
    unknown = [k for k in kinds if k not in allowed]
    if unknown:
        raise ValueError(f"unknown object kind {unknown[0]!r}; choose from "
                         f"{', '.join(KNOWN_KINDS + UNKNOWN_KINDS)}")


def simulate_base(out_dir: Path, classes: list[str], instances: int, sim: SimParams,
                  seed: int) -> str:
    """Base scenes with 1-4 objects each; true boxes in ``ground_truth.csv``."""
    _check_kinds(classes)
    with progress_bar("base scenes") as progress:
        rows = render_base_scenes(out_dir, classes, instances, sim, seed, progress=progress)
    return (f"wrote {rows['file'].nunique()} scenes with {len(rows)} objects to {out_dir} "
            f"(boxes: {Path(out_dir) / 'ground_truth.csv'})")


def simulate_capture(out_dir: Path, kind: str, sim: SimParams, seed: int,
                     views: int | None, beside: Sequence[str] = (), copies: int = 1) -> str:
    """One capture session of ``kind``: front/, back/, empty.png, poses.csv, ground_truth.csv;
    with known kinds ``beside`` it and ``copies`` of it, a mixed one."""
    _check_kinds([kind, *beside])
    with progress_bar(f"capture {kind}") as progress:
        session = capture_session(out_dir, kind, sim, seed, views_per_side=views,
                                  progress=progress, beside=beside, copies=copies)
    n = len(session.images())
    mixed = ""
    if beside or copies > 1:
        mixed = f" ({copies} of it" + (f", beside {', '.join(beside)}" if beside else "") + ")"
    return (f"wrote {n} views of {kind}{mixed} to {session.root} (front/, back/, empty.png, "
            f"poses.csv; true boxes in ground_truth.csv, for evaluation only)")
