"""Import labelled datasets (COCO JSON, YOLO txt, Pascal VOC XML, labelme JSON) and folders of
background pictures as manifest rows.

Each importer scans a source and returns an :class:`ImportResult`: manifest rows (class ids
are filled in from the registry when the change is committed) and the image files to copy to
``data/images/<session>/<path relative to the source root>``. Nothing is copied or written
here; ``repo.commit_change(reason, result.change())`` does that under the data lock.

Policy for bad input (skip with report): an image that is missing, cannot be decoded by
``cv2.imread``, or whose declared size disagrees with the decoded one is left out, and so is a
box that is empty after clipping or that uses an unsupported shape; each is listed in
``ImportResult.skipped`` as ``"<path>: <reason>"``. Boxes reaching past the image are clipped
and flagged ``clipped``. A source with *no* usable image is an :class:`ImportError_`.

Box conventions (manifest: pixels, x2/y2 exclusive): COCO ``[x, y, w, h]`` -> ``x, y, x+w,
y+h``; VOC 1-based inclusive ``xmin..xmax`` -> ``xmin-1, xmax``; YOLO normalised centre/size;
labelme rectangle corners in any order -> min/max (polygons -> their bounding box, flagged
``from_polygon``).

Roles: every imported box is ``role`` ("known", the default, or "unknown": an object trained as
background for open-set work, whose label is kept in ``class_name`` and gets no class id). A
folder of pictures without annotations (format ``images``) is imported as role "background":
pictures with no object to learn, which training shows as background and composes scenes on.

Splits: an explicit ``split`` wins; otherwise the first path component (relative to the source
root) named train/val/valid/validation/test decides, else "train".
"""

from __future__ import annotations

import json
import logging
import re
import xml.etree.ElementTree as ET
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath
from typing import Any

import cv2
import pandas as pd
import yaml

from ml.dataset.change import DataChange
from ml.dataset.fsutil import sha256_file
from ml.dataset.manifest import make_rows, rows_frame
from ml.dataset.schema import IMAGES_DIR, SPLITS

log = logging.getLogger(__name__)
IMAGE_SUFFIXES = (".jpg", ".jpeg", ".png", ".bmp", ".tif", ".tiff", ".webp")
_SESSION = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]*$")
_SPLIT_NAMES = {"train": "train", "training": "train", "val": "val", "valid": "val",
                "validation": "val", "test": "test", "testing": "test"}


class ImportError_(ValueError):  # noqa: N801 - ``ImportError`` is a builtin
    """The source cannot be imported at all (unreadable annotations, no usable image...)."""


@dataclass
class ImportResult:
    fmt: str
    session: str
    rows: pd.DataFrame
    files: dict[str, Path] = field(default_factory=dict)  # data-relative dst -> source
    skipped: list[str] = field(default_factory=list)

    @property
    def n_images(self) -> int:
        return len(self.files)

    def change(self) -> DataChange:
        return DataChange(add_files=dict(self.files), add_rows=self.rows)


@dataclass
class _Box:
    class_name: str
    x1: float
    y1: float
    x2: float
    y2: float
    flags: tuple[str, ...] = ()


def check_role(fmt: str, role: str) -> None:
    """Boxes are imported as "known" or "unknown"; a folder of pictures (``images``) as
    "background"; anything else is an :class:`ImportError_` naming the mismatch."""
    if fmt == "images" and role != "background":
        raise ImportError_(f"role {role!r}: a folder of pictures (format images) is imported "
                           "as role 'background'")
    if fmt != "images" and role not in ("known", "unknown"):
        hint = " (background pictures: a folder, format images)" if role == "background" else ""
        raise ImportError_(f"role {role!r}: imported boxes are 'known' or 'unknown'{hint}")


class _Collector:
    """Shared bookkeeping: decode and hash images, clip boxes, build rows and the skip report."""

    def __init__(self, fmt: str, root: Path, session: str, split: str | None,
                 role: str = "known") -> None:
        check_role(fmt, role)
        if not _SESSION.match(session):
            raise ImportError_(f"session {session!r}: use letters, digits, '.', '_' or '-'")
        if split is not None and split not in SPLITS:
            raise ImportError_(f"split {split!r} is not one of {', '.join(SPLITS)}")
        self.fmt, self.root, self.session, self.split, self.role = fmt, root, session, split, role
        self.rows: list[dict[str, Any]] = []
        self.files: dict[str, Path] = {}
        self.skipped: list[str] = []

    def skip(self, what: Path | str, reason: str) -> None:
        self.skipped.append(f"{what}: {reason}")

    def _relative(self, image: Path) -> PurePosixPath:
        try:
            return PurePosixPath(image.resolve().relative_to(self.root.resolve()).as_posix())
        except ValueError:
            return PurePosixPath(image.name)

    def add(self, image: Path, boxes: Iterable[_Box], declared: tuple[int, int] | None = None,
            normalised: bool = False) -> None:
        if not image.is_file():
            self.skip(image, "image file not found")
            return
        pixels = cv2.imread(str(image))
        if pixels is None:
            self.skip(image, "cv2 cannot decode the image")
            return
        height, width = pixels.shape[:2]
        if declared and declared != (width, height) and all(declared):
            self.skip(image, f"annotation says {declared[0]}x{declared[1]}, image is "
                      f"{width}x{height}")
            return
        rel = self._relative(image)
        dst = f"{IMAGES_DIR}/{self.session}/{rel}"
        if dst in self.files:
            self.skip(image, "annotated twice; the first annotation is kept")
            return
        kept = []
        for box in boxes:
            if normalised:
                box = _Box(box.class_name, box.x1 * width, box.y1 * height, box.x2 * width,
                           box.y2 * height, box.flags)
            x1, y1 = max(box.x1, 0.0), max(box.y1, 0.0)
            x2, y2 = min(box.x2, float(width)), min(box.y2, float(height))
            if x2 <= x1 or y2 <= y1:
                self.skip(image, f"box of {box.class_name!r} is empty inside the image")
                continue
            flags = box.flags + (("clipped",) if (x1, y1, x2, y2) != (box.x1, box.y1, box.x2,
                                                                         box.y2) else ())
            kept.append({"class_name": box.class_name, "role": self.role, "x1": x1, "y1": y1,
                         "x2": x2, "y2": y2, "flags": ";".join(flags)})
        self.files[dst] = image
        self.rows += make_rows(dst, sha256_file(image), width, height, kept,
                               split=self.split or infer_split(rel),
                               session=self.session, box_source=f"import:{self.fmt}")

    def result(self) -> ImportResult:
        if not self.files:
            detail = f" ({self.skipped[0]})" if self.skipped else ""
            raise ImportError_(f"{self.fmt} import of {self.root}: no usable image{detail}")
        if self.skipped:
            log.warning("%s import of %s: %d item(s) skipped, first: %s", self.fmt, self.root,
                        len(self.skipped), self.skipped[0])
        return ImportResult(self.fmt, self.session, rows_frame(self.rows), self.files,
                            self.skipped)


def infer_split(rel: PurePosixPath) -> str:
    for part in rel.parts[:-1]:
        if part.lower() in _SPLIT_NAMES:
            return _SPLIT_NAMES[part.lower()]
    return "train"


def _read_json(path: Path) -> Any:
    try:
        return json.loads(path.read_text(encoding="utf-8"))
    except (OSError, ValueError) as err:
        raise ImportError_(f"{path}: not readable JSON ({err})") from None


# -- COCO --------------------------------------------------------------------------------------
def import_coco(json_path: Path, session: str, *, images_dir: Path | None = None,
                split: str | None = None, role: str = "known") -> ImportResult:
    """COCO detection JSON; ``file_name`` is taken relative to ``images_dir`` (default: the JSON's
    folder). Crowd annotations (``iscrowd: 1``) are skipped with a report."""
    json_path = Path(json_path)
    root = Path(images_dir) if images_dir is not None else json_path.parent
    coco = _read_json(json_path)
    try:
        names = {int(c["id"]): str(c["name"]) for c in coco["categories"]}
        images = {int(i["id"]): i for i in coco["images"]}
        per_image: dict[int, list[_Box]] = {i: [] for i in images}
        col = _Collector("coco", root, session, split, role)
        for ann in coco.get("annotations", []):
            image_id, cat = int(ann["image_id"]), int(ann["category_id"])
            if image_id not in images or cat not in names:
                col.skip(json_path, f"annotation {ann.get('id')} names an unknown image/category")
                continue
            if ann.get("iscrowd", 0):
                col.skip(images[image_id]["file_name"], "crowd annotation skipped")
                continue
            x, y, w, h = (float(v) for v in ann["bbox"])
            per_image[image_id].append(_Box(names[cat], x, y, x + w, y + h))
        for image_id, info in images.items():
            declared = (int(info.get("width", 0)), int(info.get("height", 0)))
            col.add(root / info["file_name"], per_image[image_id], declared)
    except (KeyError, TypeError, ValueError) as err:
        raise ImportError_(f"{json_path}: not a COCO detection file ({err!r})") from None
    return col.result()


# -- YOLO --------------------------------------------------------------------------------------
def _yolo_names(root: Path) -> list[str]:
    for candidate in (root / "classes.txt", root / "labels" / "classes.txt"):
        if candidate.is_file():
            return [ln.strip() for ln in candidate.read_text(encoding="utf-8").splitlines()
                    if ln.strip()]
    for candidate in (root / "data.yaml", root / "dataset.yaml"):
        if candidate.is_file():
            names = (yaml.safe_load(candidate.read_text(encoding="utf-8")) or {}).get("names")
            if isinstance(names, dict):
                return [str(names[k]) for k in sorted(names, key=int)]
            if isinstance(names, list):
                return [str(n) for n in names]
            raise ImportError_(f"{candidate}: no 'names' list or mapping")
    raise ImportError_(f"{root}: YOLO import needs class names (classes.txt or data.yaml)")


def _yolo_label_file(image: Path) -> Path | None:
    candidates = [image.with_suffix(".txt")]
    parts = list(image.parts)
    if "images" in parts:
        idx = len(parts) - 1 - parts[::-1].index("images")
        parts[idx] = "labels"
        candidates.append(Path(*parts).with_suffix(".txt"))
    return next((c for c in candidates if c.is_file()), None)


def import_yolo(root: Path, session: str, *, names: Sequence[str] | None = None,
                split: str | None = None, role: str = "known") -> ImportResult:
    """YOLO txt (``class cx cy w h``, normalised). Images anywhere under ``root``; a label file
    sits beside the image or in the matching ``labels/`` folder; no label file = background."""
    root = Path(root)
    names = list(names) if names is not None else _yolo_names(root)
    col = _Collector("yolo", root, session, split, role)
    for image in _images_under(root):
        label = _yolo_label_file(image)
        boxes: list[_Box] = []
        lines = label.read_text(encoding="utf-8").splitlines() if label else []
        for number, line in enumerate(lines, 1):
            fields = line.split()
            if not fields:
                continue
            try:
                if len(fields) != 5:
                    raise ValueError("expected 5 values (segmentation rows are not supported)")
                index, (cx, cy, w, h) = int(fields[0]), (float(v) for v in fields[1:])
                if not 0 <= index < len(names):
                    raise ValueError(f"class index {index} has no name")
            except ValueError as err:
                col.skip(f"{label}:{number}", str(err))
                continue
            boxes.append(_Box(names[index], cx - w / 2, cy - h / 2, cx + w / 2, cy + h / 2))
        col.add(image, boxes, normalised=True)
    return col.result()


def _images_under(root: Path) -> list[Path]:
    return sorted(p for p in root.rglob("*") if p.suffix.lower() in IMAGE_SUFFIXES and p.is_file())


def import_images(root: Path, session: str, *, split: str | None = None,
                  role: str = "background") -> ImportResult:
    """Every picture under ``root`` as a background row (no box): e.g. the empty work area,
    the cell's surroundings, photos of clutter. Annotation files beside them are ignored."""
    root = Path(root)
    col = _Collector("images", root, session, split, role)
    if not root.is_dir():
        raise ImportError_(f"{root}: a folder of pictures is needed for role background")
    images = _images_under(root)
    if not images:
        raise ImportError_(f"{root}: no pictures ({', '.join(IMAGE_SUFFIXES)})")
    for image in images:
        col.add(image, [])
    return col.result()


# -- Pascal VOC --------------------------------------------------------------------------------
def _voc_image(xml_path: Path, root: Path, tree: ET.Element) -> Path:
    filename = (tree.findtext("filename") or "").strip()
    candidates = [xml_path.parent / filename, xml_path.parent.parent / "JPEGImages" / filename,
                  root / "JPEGImages" / filename, xml_path.with_suffix(Path(filename).suffix)]
    if tree.findtext("path"):
        candidates.append(Path(tree.findtext("path").strip()))
    return next((c for c in candidates if filename and c.is_file()), candidates[0])


def import_voc(root: Path, session: str, *, split: str | None = None,
               role: str = "known") -> ImportResult:
    """Pascal VOC XML files under ``root``; the image is looked for beside the XML, in a sibling
    ``JPEGImages/`` folder, or at ``<path>``. ``difficult`` boxes are kept, flagged."""
    root = Path(root)
    col = _Collector("voc", root, session, split, role)
    xmls = sorted(root.rglob("*.xml"))
    if not xmls:
        raise ImportError_(f"{root}: no VOC .xml files")
    for xml_path in xmls:
        try:
            tree = ET.parse(xml_path).getroot()
            size = tree.find("size")
            declared = None
            if size is not None:
                declared = (int(float(size.findtext("width") or 0)),
                            int(float(size.findtext("height") or 0)))
            boxes = []
            for obj in tree.iter("object"):
                bb = obj.find("bndbox")
                name = (obj.findtext("name") or "").strip()
                if bb is None or not name:
                    col.skip(xml_path, "object without name or bndbox")
                    continue
                xmin, ymin, xmax, ymax = (float(bb.findtext(k)) for k in
                                          ("xmin", "ymin", "xmax", "ymax"))
                flags = ("difficult",) if (obj.findtext("difficult") or "0").strip() == "1" else ()
                boxes.append(_Box(name, xmin - 1, ymin - 1, xmax, ymax, flags))
        except (ET.ParseError, TypeError, ValueError) as err:
            col.skip(xml_path, f"not a VOC annotation ({err})")
            continue
        col.add(_voc_image(xml_path, root, tree), boxes, declared)
    return col.result()


# -- labelme -----------------------------------------------------------------------------------
def import_labelme(root: Path, session: str, *, split: str | None = None,
                   role: str = "known") -> ImportResult:
    """labelme JSON files under ``root`` (``imagePath`` relative to the JSON). Rectangles give
    min/max of their two corners (any order); polygons their bounding box."""
    root = Path(root)
    col = _Collector("labelme", root, session, split, role)
    jsons = sorted(root.rglob("*.json"))
    if not jsons:
        raise ImportError_(f"{root}: no labelme .json files")
    for json_path in jsons:
        try:
            doc = _read_json(json_path)
            image = json_path.parent / str(doc["imagePath"]).replace("\\", "/")
            declared = (int(doc.get("imageWidth") or 0), int(doc.get("imageHeight") or 0))
            boxes = []
            for shape in doc.get("shapes", []):
                kind = shape.get("shape_type") or "polygon"
                xs = [float(p[0]) for p in shape["points"]]
                ys = [float(p[1]) for p in shape["points"]]
                if kind == "rectangle" and len(xs) == 2:
                    flags: tuple[str, ...] = ()
                elif kind == "polygon" and len(xs) >= 3:
                    flags = ("from_polygon",)
                else:
                    col.skip(json_path, f"{kind} shape of {shape.get('label')!r} is not a box")
                    continue
                boxes.append(_Box(str(shape["label"]), min(xs), min(ys), max(xs), max(ys),
                                  flags))
        except (ImportError_, KeyError, TypeError, ValueError, IndexError) as err:
            col.skip(json_path, f"not a labelme file ({err})")
            continue
        col.add(image, boxes, declared)
    return col.result()


IMPORTERS: dict[str, Callable[..., ImportResult]] = {
    "coco": import_coco, "yolo": import_yolo, "voc": import_voc, "labelme": import_labelme,
    "images": import_images,
}


def import_dataset(fmt: str, source: Path, session: str, **options: Any) -> ImportResult:
    """Dispatch on ``fmt`` (coco, yolo, voc, labelme, images)."""
    if fmt not in IMPORTERS:
        raise ImportError_(f"unknown format {fmt!r} (one of {', '.join(IMPORTERS)})")
    check_role(fmt, options.get("role", "background" if fmt == "images" else "known"))
    return IMPORTERS[fmt](Path(source), session, **options)
