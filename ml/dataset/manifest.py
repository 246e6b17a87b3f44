"""Read, validate and write the manifest (``data/manifest.csv``, one row per box).

The columns are :data:`ml.dataset.schema.COLUMNS`. :func:`validate` turns any frame into the
canonical typed form (columns in order, ``str``/``int64``/``float64``) or raises one
:class:`ManifestError` naming the first problem, e.g.
``manifest.csv: row 3 (images/s1/a.jpg): x2 (10.0) <= x1 (12.0)``.
"""

from __future__ import annotations

import re
from collections.abc import Iterable, Sequence
from pathlib import Path, PurePosixPath
from typing import Any

import numpy as np
import pandas as pd

from ml.dataset.classes import ClassError, ClassRegistry, utc_now
from ml.dataset.fsutil import atomic_write_text
from ml.dataset.schema import BOX_COLUMNS, COLUMNS, ROLES, SPLITS

INT_COLUMNS = ("width", "height", "class_id")
FLOAT_COLUMNS = BOX_COLUMNS
STR_COLUMNS = tuple(c for c in COLUMNS if c not in INT_COLUMNS + FLOAT_COLUMNS)
IMAGE_COLUMNS = ("image", "sha256", "width", "height", "split", "session")  # same on every row
_SHA256 = re.compile(r"^[0-9a-f]{64}$")
_SOURCES = ("manual", "sim")
_SOURCE_PREFIXES = ("import:", "auto:")


class ManifestError(ValueError):
    """The manifest is unreadable or breaks the schema; the message names the first problem."""


def empty_manifest() -> pd.DataFrame:
    return validate(pd.DataFrame({c: [] for c in COLUMNS}))


def _fail(source: str, frame: pd.DataFrame, bad: pd.Series, problem: Any) -> None:
    """Raise for the first row where ``bad`` holds; ``problem`` maps that row to a message."""
    if not bad.any():
        return
    positions = np.flatnonzero(bad.to_numpy())
    pos = int(positions[0])
    row = frame.iloc[pos]
    text = problem(row) if callable(problem) else problem
    more = len(positions) - 1
    suffix = f" (and {more} more row{'s' if more > 1 else ''})" if more else ""
    raise ManifestError(f"{source}: row {pos + 1} ({row['image'] or '?'}): {text}{suffix}")


def _coerce(df: pd.DataFrame, source: str) -> pd.DataFrame:
    missing = [c for c in COLUMNS if c not in df.columns]
    if missing:
        raise ManifestError(f"{source}: missing column(s): {', '.join(missing)}")
    extra = [str(c) for c in df.columns if c not in COLUMNS]
    if extra:
        raise ManifestError(f"{source}: unexpected column(s): {', '.join(extra)}")
    raw = df.loc[:, list(COLUMNS)].reset_index(drop=True)
    named = raw.assign(image=raw["image"].where(raw["image"].notna(), "").astype(str))
    out = pd.DataFrame(index=raw.index)
    for col in COLUMNS:
        values = raw[col]
        if col in STR_COLUMNS:
            out[col] = values.where(values.notna(), "").astype(str)
            continue
        text = values.where(values.notna(), "").astype(str).str.strip()
        number = pd.to_numeric(text.where(text != "", np.nan), errors="coerce")
        _fail(source, named, (text != "") & number.isna(),
              lambda r, c=col: f"{c} {r[c]!r} is not a number")
        if col in INT_COLUMNS:
            _fail(source, named, number.isna(),
                  f"{col} is empty")
            _fail(source, named, number != number.round(),
                  lambda r, c=col: f"{c} {r[c]!r} is not an integer")
            out[col] = number.astype("int64")
        else:
            out[col] = number.astype("float64")
    return out


def validate(
    df: pd.DataFrame, classes: ClassRegistry | None = None, source: str = "manifest"
) -> pd.DataFrame:
    """The canonical typed copy of ``df``; :class:`ManifestError` on the first problem.

    With ``classes``, every known row's ``class_id`` must be the registry's id for its
    ``class_name`` (retired classes still resolve).
    """
    m = _coerce(df, source)
    img = m["image"]
    path_ok = img.map(is_clean_relpath)
    _fail(source, m, ~path_ok, "image must be a relative POSIX path inside data/ (no '..')")
    _fail(source, m, ~m["sha256"].str.match(_SHA256), "sha256 must be 64 lowercase hex digits")
    _fail(source, m, (m["width"] < 1) | (m["height"] < 1),
          lambda r: f"image size {r['width']}x{r['height']} must be positive")
    _fail(source, m, ~m["role"].isin(ROLES),
          lambda r: f"role {r['role']!r} is not one of {', '.join(ROLES)}")
    _fail(source, m, ~m["split"].isin(SPLITS),
          lambda r: f"split {r['split']!r} is not one of {', '.join(SPLITS)}")
    src = m["box_source"]
    _fail(source, m, ~(src.isin(_SOURCES) | src.str.startswith(_SOURCE_PREFIXES)),
          lambda r: f"box_source {r['box_source']!r} is not manual, sim, import:<format> "
          "or auto:<labeler>")
    _fail(source, m, m["session"] == "", "session is empty")

    known, background = m["role"] == "known", m["role"] == "background"
    _fail(source, m, known & (m["class_name"] == ""), "a known row needs a class_name")
    _fail(source, m, known & (m["class_id"] < 1),
          lambda r: f"class_id {r['class_id']} of a known row must be >= 1")
    _fail(source, m, ~known & (m["class_id"] != -1),
          lambda r: f"class_id must be -1 for role {r['role']!r} (got {r['class_id']})")
    _fail(source, m, background & (m["class_name"] != ""), "a background row has no class_name")

    box = m[list(BOX_COLUMNS)]
    nbox = box.notna().sum(axis=1)
    _fail(source, m, (nbox > 0) & (nbox < 4), "x1, y1, x2, y2 must be all set or all empty")
    has_box = nbox == 4
    _fail(source, m, known & ~has_box, "a known row needs a box")
    _fail(source, m, background & has_box, "a background row has no box")
    _fail(source, m, has_box & (m["x2"] <= m["x1"]), lambda r: f"x2 ({r['x2']}) <= x1 ({r['x1']})")
    _fail(source, m, has_box & (m["y2"] <= m["y1"]), lambda r: f"y2 ({r['y2']}) <= y1 ({r['y1']})")
    outside = (m["x1"] < 0) | (m["y1"] < 0) | (m["x2"] > m["width"]) | (m["y2"] > m["height"])
    _fail(source, m, has_box & outside,
          lambda r: f"box ({r['x1']}, {r['y1']}, {r['x2']}, {r['y2']}) is outside the "
          f"{r['width']}x{r['height']} image")

    grouped = m.groupby("image", sort=False)
    for col in IMAGE_COLUMNS[1:]:
        differs = grouped[col].transform("nunique") > 1
        _fail(source, m, differs, f"rows of this image disagree on {col}")
    alone = grouped["role"].transform("size") == 1
    _fail(source, m, background & ~alone, "a background row must be its image's only row")

    if classes is not None:
        def matches(name: str, class_id: int) -> bool:
            try:
                return classes.name_of(class_id) == name
            except ClassError:
                return False

        pairs = m.loc[known, ["class_name", "class_id"]].drop_duplicates()
        ok = {(n, int(i)): matches(n, int(i)) for n, i in pairs.itertuples(index=False)}
        bad = known & pd.Series([not ok.get((n, int(i)), True) for n, i in
                                 zip(m["class_name"], m["class_id"], strict=True)], index=m.index)
        _fail(source, m, bad, lambda r: f"class {r['class_name']!r} with id {r['class_id']} does "
              "not match classes.json")
    return m


def is_clean_relpath(value: str) -> bool:
    if not value or "\\" in value:
        return False
    path = PurePosixPath(value)
    return not path.is_absolute() and ".." not in path.parts and str(path) == value


def read_manifest(path: Path, classes: ClassRegistry | None = None) -> pd.DataFrame:
    """Read and validate ``path``; a missing file is an empty manifest."""
    path = Path(path)
    if not path.exists():
        return empty_manifest()
    try:
        raw = pd.read_csv(path, dtype=str, keep_default_na=False)
    except (OSError, ValueError) as err:
        raise ManifestError(f"{path.name}: cannot be read as CSV ({err})") from None
    return validate(raw, classes, source=path.name)


def write_manifest(df: pd.DataFrame, path: Path, classes: ClassRegistry | None = None) -> None:
    """Validate, then write atomically (temp file + fsync + ``os.replace``)."""
    path = Path(path)
    canonical = validate(df, classes, source=path.name)
    atomic_write_text(path, canonical.to_csv(index=False, lineterminator="\n"))


def make_rows(
    image: str,
    sha256: str,
    width: int,
    height: int,
    boxes: Sequence[dict[str, Any]],
    *,
    split: str,
    session: str,
    box_source: str,
    added_at: str | None = None,
) -> list[dict[str, Any]]:
    """Manifest rows for one image.

    ``boxes`` holds dicts with ``class_name``, ``x1``..``y2`` and optionally ``role`` (default
    "known"), ``class_id`` (default -1: :func:`assign_class_ids` fills it) and ``flags``.
    No boxes gives the single background row.
    """
    base = {"image": image, "sha256": sha256, "width": int(width), "height": int(height),
            "split": split, "session": session, "box_source": box_source,
            "added_at": added_at or utc_now()}
    if not boxes:
        return [{**base, "class_name": "", "class_id": -1, "role": "background", "flags": "",
                 **dict.fromkeys(BOX_COLUMNS, np.nan)}]
    return [{**base, "class_name": b["class_name"], "class_id": int(b.get("class_id", -1)),
             "role": b.get("role", "known"), "flags": b.get("flags", ""),
             **{c: float(b[c]) for c in BOX_COLUMNS}} for b in boxes]


def rows_frame(rows: Iterable[dict[str, Any]]) -> pd.DataFrame:
    """A frame with exactly the manifest columns (not yet validated)."""
    return pd.DataFrame(list(rows), columns=list(COLUMNS))


def assign_class_ids(
    df: pd.DataFrame, classes: ClassRegistry, add_new: bool = True
) -> pd.DataFrame:
    """Copy of ``df`` whose known rows carry the registry ids (new names added when ``add_new``)."""
    out = df.copy()
    known = out["role"] == "known"
    lookup = classes.ensure if add_new else classes.id_of
    ids = {name: lookup(name) for name in dict.fromkeys(out.loc[known, "class_name"])}
    out["class_id"] = out["class_id"].astype("int64")
    out.loc[known, "class_id"] = out.loc[known, "class_name"].map(ids).astype("int64")
    return out


def append_rows(df: pd.DataFrame, new: pd.DataFrame) -> pd.DataFrame:
    """``df`` + ``new``; an image of ``new`` that ``df`` already holds is an error."""
    clash = sorted(set(df["image"]) & set(new["image"]))
    if clash:
        more = f" (and {len(clash) - 1} more)" if len(clash) > 1 else ""
        raise ManifestError(f"image {clash[0]} is already in the manifest{more}")
    if df.empty:
        return new.reset_index(drop=True)
    return pd.concat([df, new], ignore_index=True)


def images_of(df: pd.DataFrame) -> pd.DataFrame:
    """One row per image: image, sha256, width, height, split, session, n_boxes (known boxes)."""
    known_box = (df["role"] == "known") & df["x1"].notna()
    per_image = df.assign(_box=known_box).groupby("image", sort=False)
    out = per_image[list(IMAGE_COLUMNS[1:])].first()
    out["n_boxes"] = per_image["_box"].sum().astype("int64")
    return out.reset_index()


def rows_for_split(df: pd.DataFrame, split: str) -> pd.DataFrame:
    if split not in SPLITS:
        raise ManifestError(f"split {split!r} is not one of {', '.join(SPLITS)}")
    return df[df["split"] == split].reset_index(drop=True)


def boxes_by_image(df: pd.DataFrame) -> dict[str, pd.DataFrame]:
    """image -> its rows, in manifest order."""
    return {name: rows.reset_index(drop=True) for name, rows in df.groupby("image", sort=False)}
