"""The robot's capture manifest ``poses.csv``: ``file`` (relative to the session root, e.g.
``front/front_000.jpg``, or a bare file name) plus any pose columns (``side``, ``view``,
``azimuth_deg``, ``elevation_deg``, ``rotation_deg``, ``scale`` from the simulator). A manifest
that cannot be used is a warning, never a failure: the views are ingested without poses."""

from __future__ import annotations

from pathlib import Path

import pandas as pd

MAX_POSES_BYTES = 5_000_000


def read_poses(path: Path | None, warnings: list[str]) -> pd.DataFrame | None:
    """``poses.csv`` as read, or None (missing, too big, unreadable, no ``file`` column)."""
    if path is None:
        return None
    try:
        if path.stat().st_size > MAX_POSES_BYTES:
            raise ValueError(f"over {MAX_POSES_BYTES} bytes")
        poses = pd.read_csv(path, dtype={"file": str})
    except (OSError, ValueError, pd.errors.ParserError, UnicodeDecodeError) as err:
        warnings.append(f"{path}: not a usable capture manifest ({str(err).splitlines()[0][:80]}); "
                        "views kept without poses")
        return None
    if "file" not in poses.columns:
        warnings.append(f"{path}: no 'file' column; views kept without poses")
        return None
    return poses


def attach_poses(frame: pd.DataFrame, poses: pd.DataFrame | None,
                 warnings: list[str]) -> tuple[pd.DataFrame, list[str]]:
    """``frame`` (with ``name``: path relative to the session root) joined with the pose
    columns; a column that ``frame`` has too (``side``) becomes ``pose_<column>``. Views are
    matched by relative path, else by a file name that is unique in the manifest."""
    if poses is None or poses.empty:
        return frame, []
    poses = poses.drop_duplicates("file")
    rename = {c: f"pose_{c}" if c in frame.columns else c for c in poses.columns if c != "file"}
    table = poses.rename(columns=rename).set_index("file")
    base = poses["file"].map(lambda f: Path(str(f)).name)
    unique = base[~base.duplicated(keep=False)]
    by_name = dict(zip(unique, poses.loc[unique.index, "file"], strict=True))
    keys = [n if n in table.index else by_name.get(Path(n).name) for n in frame["name"]]
    missing = sum(k is None for k in keys)
    if missing:
        warnings.append(f"poses.csv: no pose for {missing} of {len(keys)} views")
    rows = table.reindex([k if k is not None else "\0" for k in keys]).reset_index(drop=True)
    columns = list(rename.values())
    return pd.concat([frame.reset_index(drop=True), rows[columns]], axis=1), columns
