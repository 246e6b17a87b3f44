"""Datasets of simulated work-area photos with true boxes: base scenes and unknown objects.

Rows are (file, class_name, x1, y1, x2, y2, width, height): ``file`` relative to ``out_dir``,
boxes in pixels with x2/y2 exclusive, ``width``/``height`` the image size.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd

from ml.config import SimParams
from ml.sim.camera import write_image
from ml.sim.compose import Placed, box_iou, box_overlap_small, warp_sprite
from ml.sim.cutouts import CutoutLibrary
from ml.sim.lighting import paper_texture, sample_lighting
from ml.sim.objects import View, kind_def
from ml.sim.rng import make_rng
from ml.sim.scene import photograph
from ml.sim.subject import Subject, cutout_subject, procedural_subject, render_subject

COLUMNS = ("file", "class_name", "x1", "y1", "x2", "y2", "width", "height")
Progress = Callable[[int, int], None] | None
_MARGIN = 2  # px kept free between a planned box and the image border
_TRIES = 40


def check_kinds(names: Sequence[str], cutouts: CutoutLibrary | None = None) -> None:
    """Raise ``ValueError`` naming each class that is no procedural kind and not in ``cutouts``."""
    real = set(cutouts.classes) if cutouts is not None else set()
    bad = []
    for name in names:
        if name in real:
            continue
        try:
            kind_def(name)
        except KeyError:
            bad.append(name)
    if bad:
        raise ValueError(f"unknown object kind(s): {', '.join(bad)}")


def make_subject(name: str, rng: np.random.Generator, cutouts: CutoutLibrary | None) -> Subject:
    """A real object when ``cutouts`` has class ``name``, else a procedural instance."""
    if cutouts is not None and name in cutouts.classes:
        return cutout_subject(cutouts, name, rng)
    return procedural_subject(name, rng)


def object_size(
    subject: Subject, rng: np.random.Generator, sim: SimParams, zoom: float = 1.0
) -> float:
    """Longest extent in pixels for ``subject`` in a scene (at most 90 % of the short side)."""
    short = min(sim.image_width, sim.image_height)
    size = rng.uniform(sim.object_size_min, sim.object_size_max) * short * subject.size * zoom
    return float(min(size, 0.9 * short))


def random_tilt(rng: np.random.Generator, sim: SimParams) -> tuple[float, float]:
    """Keystone strengths (kx, ky) within +-``sim.tilt_max``."""
    return float(rng.uniform(-sim.tilt_max, sim.tilt_max)), float(
        rng.uniform(-sim.tilt_max, sim.tilt_max)
    )


def _pose_sprite(subject: Subject, size: float, light, rng, sim: SimParams) -> Placed:
    side = "front" if rng.random() < 0.5 else "back"
    view = View(0.0, float(rng.uniform(55.0, 90.0)), float(rng.uniform(0.0, 360.0)), side)
    roll = float(rng.uniform(0.0, 360.0)) if subject.is_cutout else 0.0
    mirror = bool(subject.is_cutout and rng.random() < 0.5)
    sprite, _, _ = render_subject(subject, view, size, light, roll, rng, mirror=mirror)
    return warp_sprite(sprite, (0.0, 0.0), roll, random_tilt(rng, sim))


def place_free(
    placed: Placed, boxes: list[tuple[int, int, int, int]], rng: np.random.Generator, sim: SimParams
) -> Placed | None:
    """``placed`` moved to a random spot with its box inside the image and overlapping every
    box in ``boxes`` with IoU < ``sim.max_box_iou`` (and covering at most half of the smaller
    one); None when no spot is found."""
    local = placed.local_box()
    if local is None:
        return None
    bw, bh = local[2] - local[0], local[3] - local[1]
    free_w, free_h = sim.image_width - bw - 2 * _MARGIN, sim.image_height - bh - 2 * _MARGIN
    if free_w < 0 or free_h < 0:
        return None
    for _ in range(_TRIES):
        bx = _MARGIN + int(rng.integers(0, free_w + 1))
        by = _MARGIN + int(rng.integers(0, free_h + 1))
        box = (bx, by, bx + bw, by + bh)
        if all(
            box_iou(box, b) < sim.max_box_iou and box_overlap_small(box, b) <= 0.5 for b in boxes
        ):
            return placed.moved(bx - local[0], by - local[1])
    return None


def _scene(
    names: list[str], rng: np.random.Generator, sim: SimParams, cutouts: CutoutLibrary | None
):
    """Photograph ``names`` in one scene: (image, [(name, box)], names that did not fit)."""
    light = sample_lighting(rng, sim)
    paper = paper_texture(rng, sim.image_height, sim.image_width, sim.paper_texture)
    planned = []
    for name in names:
        subject = make_subject(name, rng, cutouts)
        size = object_size(subject, rng, sim)
        planned.append((size, name, subject))
    planned.sort(key=lambda t: -t[0])  # big first: they are the hardest to fit
    placed, kept, boxes, left = [], [], [], []
    for size, name, subject in planned:
        spot = None
        for _ in range(1 if boxes else 5):  # alone and still too big: shrink it
            spot = place_free(_pose_sprite(subject, size, light, rng, sim), boxes, rng, sim)
            if spot is not None:
                break
            size *= 0.8
        if spot is None:
            left.append(name)
            continue
        placed.append(spot)
        kept.append(name)
        boxes.append(spot.box())
    order = rng.permutation(len(placed))  # stacking order independent of size
    placed = [placed[i] for i in order]
    kept = [kept[i] for i in order]
    image, true_boxes = photograph(placed, light, paper, rng, sim)
    results = [(n, b) for n, b in zip(kept, true_boxes, strict=True) if b is not None]
    left += [n for n, b in zip(kept, true_boxes, strict=True) if b is None]
    return image, results, left


def _rows(file: str, results, sim: SimParams) -> list[dict]:
    return [
        {
            "file": file,
            "class_name": name,
            "x1": b[0],
            "y1": b[1],
            "x2": b[2],
            "y2": b[3],
            "width": sim.image_width,
            "height": sim.image_height,
        }
        for name, b in results
    ]


def _finish(rows: list[dict], out_dir: Path, csv_name: str) -> pd.DataFrame:
    df = pd.DataFrame(rows, columns=list(COLUMNS))
    df = df.astype({c: "int64" for c in COLUMNS[2:]})
    df.to_csv(out_dir / csv_name, index=False)
    return df


def render_base_scenes(
    out_dir: str | Path,
    classes: Sequence[str],
    instances_per_class: int,
    sim: SimParams,
    seed: int,
    image_format: str = "jpg",
    jpeg_quality: int = 92,
    progress: Progress = None,
    cutouts: CutoutLibrary | None = None,
    subdir: str = "images",
    prefix: str = "base",
    csv_name: str = "ground_truth.csv",
) -> pd.DataFrame:
    """Render scenes of ``sim.objects_per_scene_min..max`` objects until each class has exactly
    ``instances_per_class`` boxes.

    Images go to ``out_dir/subdir/<prefix>_<n>.<ext>``; the rows (see module doc) are returned
    and written to ``out_dir/csv_name``. Classes found in ``cutouts`` use real cut-outs, the
    others procedural kinds. ``progress(done, total)`` is called after every image (``total``
    is an estimate that grows if objects had to be moved to extra scenes).
    """
    check_kinds(classes, cutouts)
    out_dir = Path(out_dir)
    plan_rng = make_rng(seed, "base-plan")
    pool = [c for c in classes for _ in range(instances_per_class)]
    pool = [pool[i] for i in plan_rng.permutation(len(pool))]
    mean_n = (sim.objects_per_scene_min + sim.objects_per_scene_max) / 2
    rows: list[dict] = []
    index = 0
    while pool:
        n = int(plan_rng.integers(sim.objects_per_scene_min, sim.objects_per_scene_max + 1))
        names, pool = pool[:n], pool[n:]
        rng = make_rng(seed, "base-scene", index)
        image, results, left = _scene(names, rng, sim, cutouts)
        pool = left + pool  # what did not fit goes first into the next scene
        if results:
            file = f"{subdir}/{prefix}_{index:05d}.{image_format}"
            write_image(out_dir / file, image, image_format, jpeg_quality)
            rows += _rows(file, results, sim)
        index += 1
        if progress is not None:
            progress(index, index + math.ceil(len(pool) / mean_n))
    return _finish(rows, out_dir, csv_name)


def render_unknown_images(
    out_dir: str | Path,
    kinds: Sequence[str],
    images_per_kind: int,
    sim: SimParams,
    seed: int,
    image_format: str = "jpg",
    jpeg_quality: int = 92,
    progress: Progress = None,
    cutouts: CutoutLibrary | None = None,
    subdir: str = "images",
    prefix: str = "unknown",
    csv_name: str = "unknown_ground_truth.csv",
) -> pd.DataFrame:
    """``images_per_kind`` photos of one instance of each kind in ``kinds`` (one object per
    photo, new pose and lighting each time); class_name = the kind. Same outputs as
    :func:`render_base_scenes`."""
    check_kinds(kinds, cutouts)
    out_dir = Path(out_dir)
    rows: list[dict] = []
    total = len(kinds) * images_per_kind
    done = 0
    for kind in kinds:
        subject = make_subject(kind, make_rng(seed, "unknown-object", kind), cutouts)
        for k in range(images_per_kind):
            rng = make_rng(seed, "unknown-image", kind, k)
            light = sample_lighting(rng, sim)
            paper = paper_texture(rng, sim.image_height, sim.image_width, sim.paper_texture)
            placed, size = None, object_size(subject, rng, sim)
            while placed is None:
                placed = place_free(_pose_sprite(subject, size, light, rng, sim), [], rng, sim)
                size *= 0.8
            image, boxes = photograph([placed], light, paper, rng, sim)
            file = f"{subdir}/{prefix}_{kind}_{k:03d}.{image_format}"
            write_image(out_dir / file, image, image_format, jpeg_quality)
            rows += _rows(file, [(kind, boxes[0])] if boxes[0] else [], sim)
            done += 1
            if progress is not None:
                progress(done, total)
    return _finish(rows, out_dir, csv_name)
