"""The manifest's columns: the contract between the dataset registry and everything that reads it.

One row per box. An image with several objects has several rows; an image with no object of a
known class (a background or unknown-object picture) has one row whose ``role`` says so.

Columns:
    image       path of the image relative to ``data/`` (POSIX separators)
    sha256      hex digest of the image file's bytes
    width, height   image size in pixels
    class_name  the object's class ("" for a plain background image)
    class_id    stable id from the class registry (``classes.json``); -1 when role != "known"
    role        "known" (a class the detector learns), "unknown" (an object trained as
                background, for open-set work) or "background" (no object at all)
    x1, y1, x2, y2  box in pixels, x2/y2 exclusive; NaN when the row has no box
    box_source  "manual", "sim", "import:<format>" or "auto:<labeler>"
    flags       label-quality flags joined by ";" ("" when none)
    split       "train", "val" or "test"
    session     the capture session or import the image came from
    added_at    ISO-8601 UTC time the row was added
"""

from __future__ import annotations

COLUMNS: tuple[str, ...] = (
    "image",
    "sha256",
    "width",
    "height",
    "class_name",
    "class_id",
    "role",
    "x1",
    "y1",
    "x2",
    "y2",
    "box_source",
    "flags",
    "split",
    "session",
    "added_at",
)
BOX_COLUMNS: tuple[str, ...] = ("x1", "y1", "x2", "y2")
ROLES: tuple[str, ...] = ("known", "unknown", "background")
SPLITS: tuple[str, ...] = ("train", "val", "test")
MANIFEST_FILE = "manifest.csv"
CLASSES_FILE = "classes.json"
IMAGES_DIR = "images"
