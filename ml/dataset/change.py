"""A described change to ``data/`` (new images + rows, classes added or retired, images removed).

:class:`DataChange` only edits a data folder; :meth:`ml.dataset.versioning.DataRepo.commit_change`
applies it under the lock and the journal, then versions the result. Image files are *copied*
from their sources, never moved, so a failed change loses nothing that was captured.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import pandas as pd

from ml.dataset.classes import ClassRegistry
from ml.dataset.fsutil import atomic_copy, sha256_file
from ml.dataset.manifest import (
    ManifestError,
    append_rows,
    assign_class_ids,
    is_clean_relpath,
    read_manifest,
    validate,
    write_manifest,
)
from ml.dataset.schema import CLASSES_FILE, MANIFEST_FILE


@dataclass
class DataChange:
    """What a change does. Applied in this order: add classes, remove images, add files and rows,
    retire classes.

    add_files:      data-relative destination (e.g. ``images/s1/a.jpg``) -> source file to copy
    add_rows:       manifest rows to append; known rows get their ``class_id`` from the registry
                    (new class names are registered), so importers may leave it at -1
    add_classes:    names to register (an already active name is an error)
    retire_classes: names to retire (rows stay; ids are never reused)
    remove_images:  data-relative image paths whose rows and files are dropped
    added_at:       time stamp for the classes this change registers (default: now)
    """

    add_files: Mapping[str, Path] = field(default_factory=dict)
    add_rows: pd.DataFrame | None = None
    add_classes: Sequence[str] = ()
    retire_classes: Sequence[str] = ()
    remove_images: Sequence[str] = ()
    added_at: str | None = None

    def describe(self) -> dict[str, Any]:
        """A JSON-able summary for the journal."""
        return {
            "add_files": sorted(self.add_files),
            "add_rows": 0 if self.add_rows is None else len(self.add_rows),
            "add_classes": list(self.add_classes),
            "retire_classes": list(self.retire_classes),
            "remove_images": list(self.remove_images),
        }

    def apply(self, data_dir: Path) -> None:
        data_dir = Path(data_dir)
        classes = ClassRegistry.load(data_dir / CLASSES_FILE)
        manifest = read_manifest(data_dir / MANIFEST_FILE, classes)
        for name in self.add_classes:
            classes.add(name, added_at=self.added_at)

        if self.remove_images:
            unknown = sorted(set(self.remove_images) - set(manifest["image"]))
            if unknown:
                raise ManifestError(f"cannot remove {unknown[0]}: not in the manifest")
            manifest = manifest[~manifest["image"].isin(self.remove_images)]
            for image in self.remove_images:
                (data_dir / image).unlink(missing_ok=True)

        for dst in self.add_files:
            if not is_clean_relpath(dst):
                raise ManifestError(f"destination {dst!r} must be a relative POSIX path")
            if (data_dir / dst).exists():
                raise ManifestError(f"data/{dst} already exists")
        for dst, src in self.add_files.items():
            if not Path(src).is_file():
                raise ManifestError(f"source {src} of data/{dst} is not a file")
            atomic_copy(Path(src), data_dir / dst)

        if self.add_rows is not None and len(self.add_rows):
            new = assign_class_ids(self.add_rows, classes)
            new = validate(new, classes, source="new rows")
            for image, sha in new.groupby("image", sort=False)["sha256"].first().items():
                path = data_dir / image
                if not path.is_file():
                    raise ManifestError(f"new rows name {image}, which is not in data/")
                if image in self.add_files and sha256_file(path) != sha:
                    raise ManifestError(f"{image}: the copied file does not match its sha256")
            manifest = append_rows(manifest, new)

        for name in self.retire_classes:
            classes.retire(name)
        classes.save(data_dir / CLASSES_FILE)
        write_manifest(manifest, data_dir / MANIFEST_FILE, classes)


def check_data_dir(data_dir: Path) -> pd.DataFrame:
    """Validate ``data/``: manifest against ``classes.json``, every image file present."""
    data_dir = Path(data_dir)
    classes = ClassRegistry.load(data_dir / CLASSES_FILE)
    manifest = read_manifest(data_dir / MANIFEST_FILE, classes)
    missing = [img for img in dict.fromkeys(manifest["image"]) if not (data_dir / img).is_file()]
    if missing:
        more = f" (and {len(missing) - 1} more)" if len(missing) > 1 else ""
        raise ManifestError(f"{MANIFEST_FILE}: image {missing[0]} is not in data/{more}")
    return manifest
