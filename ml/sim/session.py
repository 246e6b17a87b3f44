"""A capture session of the robot cell: one object photographed from all around, flipped, again.

Folder layout written by :func:`capture_session`::

    out_dir/
      empty.png             the empty work area under the same lamp (taken before the object)
      front/front_000.jpg   views_per_side views of the front side
      back/back_000.jpg     ... of the flipped object
      poses.csv             file, side, view, azimuth_deg, elevation_deg, rotation_deg, scale
      ground_truth.csv      file, class_name, x1, y1, x2, y2, width, height (evaluation only;
                            a row an object: a mixed session lists the known ones beside too)

A *mixed* session (``beside``, ``copies``) photographs the object with known objects standing
beside it, or as several copies: the camera circles them all, so their places turn in the
picture from view to view, and it stands back to keep them in view.

The lamp rides on the robot with the camera, so the light stays put in the image while the
camera circles the object: the object turns in the picture, its shadow keeps its direction.
Small per-view changes remain (lamp jitter, camera position over the paper, exposure, blur).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np
import pandas as pd

from ml.config import SimParams
from ml.sim.camera import write_image
from ml.sim.compose import Placed, warp_sprite
from ml.sim.cutouts import CutoutLibrary
from ml.sim.lighting import Lighting, paper_texture, sample_lighting
from ml.sim.objects import SIDES, View
from ml.sim.rng import make_rng
from ml.sim.scene import photograph
from ml.sim.scenes import COLUMNS, object_size, random_tilt
from ml.sim.subject import Subject, cutout_subject, procedural_subject, render_subject, side_views

POSE_COLUMNS = ("file", "side", "view", "azimuth_deg", "elevation_deg", "rotation_deg", "scale")
_MAX_SESSION_SIZE = 0.75  # of the image's short side
_MIXED_ZOOM = 0.5  # a mixed session's camera stands this much further back (sizes x this)
_MIXED_GAP = 1.4  # centre distance to a neighbour: this x the half sizes of the two (apart, not touching)


@dataclass(frozen=True)
class CaptureSession:
    """Paths of one capture session on disk (see the module doc for the layout)."""

    root: Path
    kind: str
    class_name: str
    views_per_side: int
    front_dir: Path
    back_dir: Path
    empty_image: Path
    poses_csv: Path
    ground_truth_csv: Path

    def images(self) -> list[Path]:
        """All view images, front first, in capture order."""
        return sorted(self.front_dir.iterdir()) + sorted(self.back_dir.iterdir())

    def poses(self) -> pd.DataFrame:
        """The capture manifest."""
        return pd.read_csv(self.poses_csv)

    def ground_truth(self) -> pd.DataFrame:
        """The true boxes (for evaluating a labeler, never for training it)."""
        return pd.read_csv(self.ground_truth_csv)


def _fit(placed: Placed, width: int, height: int) -> Placed | None:
    """``placed`` shifted so its box lies inside the image; None if it is too big."""
    box = placed.box()
    if box is None or box[2] - box[0] > width - 4 or box[3] - box[1] > height - 4:
        return None
    dx = max(0, 2 - box[0]) - max(0, box[2] - (width - 2))
    dy = max(0, 2 - box[1]) - max(0, box[3] - (height - 2))
    return placed.moved(placed.x0 + dx, placed.y0 + dy)


def _view(
    subject: Subject,
    side: str,
    k: int,
    n: int,
    start: dict,
    base_size: float,
    light: Lighting,
    rng: np.random.Generator,
    sim: SimParams,
) -> tuple[Placed, dict]:
    """Render view ``k`` of ``n`` of one side; returns the placed sprite and its pose row."""
    azimuth = (start["azimuth"] + 360.0 * (k + rng.uniform(-0.25, 0.25)) / n) % 360.0
    elevation = float(rng.uniform(50.0, 85.0))
    roll = float(rng.normal(0.0, 6.0))
    scale = float(rng.uniform(0.88, 1.12))
    view = View(azimuth, elevation, start["yaw"], side)
    options = side_views(subject, side) if subject.is_cutout else ()
    cutout = options[k % len(options)] if options else None
    width, height = sim.image_width, sim.image_height
    jitter = rng.normal(0.0, 0.03, 2) * [width, height]
    center = (
        width / 2 + start["offset"][0] + jitter[0],
        height / 2 + start["offset"][1] + jitter[1],
    )
    tilt = random_tilt(rng, sim)
    while True:
        sprite, az, el = render_subject(subject, view, base_size * scale, light, roll, rng, cutout)
        placed = _fit(warp_sprite(sprite, center, roll, tilt), width, height)
        if placed is not None:
            break
        scale *= 0.85
    turn = roll if subject.is_cutout else start["yaw"] - azimuth + roll
    pose = {
        "side": side,
        "view": k,
        "azimuth_deg": round(float(az), 3),
        "elevation_deg": round(float(el), 3),
        "rotation_deg": round(turn % 360.0, 3),
        "scale": round(scale, 4),
    }
    return placed, pose


def capture_session(
    out_dir: str | Path,
    kind: str,
    sim: SimParams,
    seed: int,
    views_per_side: int | None = None,
    cutouts: CutoutLibrary | None = None,
    class_name: str | None = None,
    image_format: str = "jpg",
    jpeg_quality: int = 92,
    progress: Callable[[int, int], None] | None = None,
    beside: Sequence[str] = (),
    copies: int = 1,
) -> CaptureSession:
    """Simulate the cell teaching one object: ``views_per_side`` (default
    ``sim.views_per_side``) photos of each side, plus ``empty.png``, ``poses.csv`` and
    ``ground_truth.csv`` under ``out_dir`` (layout in the module doc).

    ``kind`` is a procedural kind, or with ``cutouts`` a class or instance of that library (a
    real object, front = its views with azimuth < 180). ``class_name`` (default: the kind /
    the cut-out's class) goes into ``ground_truth.csv``. ``progress(done, total)`` after each
    image. Byte-identical output for the same arguments. ``beside``: procedural kinds standing
    beside the object in every view (a mixed session); ``copies``: how many of the object.
    """
    n = sim.views_per_side if views_per_side is None else int(views_per_side)
    if n < 1:
        raise ValueError("views_per_side must be >= 1")
    if copies < 1:
        raise ValueError("copies must be >= 1")
    rng = make_rng(seed, "session", kind)
    if cutouts is not None:
        subject = cutout_subject(cutouts, kind, rng, class_name)
    else:
        subject = procedural_subject(kind, rng)
    name = class_name or subject.class_name
    root = Path(out_dir)
    session = CaptureSession(
        root,
        kind,
        name,
        n,
        root / "front",
        root / "back",
        root / "empty.png",
        root / "poses.csv",
        root / "ground_truth.csv",
    )
    width, height = sim.image_width, sim.image_height
    light = sample_lighting(rng, sim)
    margin = max(2, round(0.03 * width))
    paper = paper_texture(rng, height + 2 * margin, width + 2 * margin, sim.paper_texture)
    short = min(width, height)
    base_size = min(object_size(subject, rng, sim, sim.session_zoom), _MAX_SESSION_SIZE * short)
    neighbours = _neighbours(subject, name, beside, copies, base_size, seed, kind, sim)
    if neighbours:
        base_size *= _MIXED_ZOOM
    empty, _ = photograph(
        [],
        light,
        paper[margin:-margin, margin:-margin],
        make_rng(seed, "session", kind, "empty"),
        sim,
    )
    write_image(session.empty_image, empty, "png")
    poses, truth = [], []
    total, done = 2 * n, 0
    for side in SIDES:
        start = {
            "yaw": rng.uniform(0, 360),
            "azimuth": rng.uniform(0, 360),
            "offset": rng.normal(0.0, 0.04, 2) * [width, height],
        }
        folder = session.front_dir if side == "front" else session.back_dir
        for k in range(n):
            vr = make_rng(seed, "session", kind, side, k)
            view_light = replace(light, azimuth=light.azimuth + math.radians(vr.normal(0.0, 2.0)))
            placed, pose = _view(subject, side, k, n, start, base_size, view_light, vr, sim)
            around = _place_neighbours(neighbours, placed, pose, view_light, vr, sim)
            dx, dy = (int(v) for v in vr.integers(0, 2 * margin + 1, 2))
            crop = paper[dy : dy + height, dx : dx + width]
            image, boxes = photograph([placed, *(p for p, _ in around)], view_light, crop, vr, sim)
            file = f"{side}/{side}_{k:03d}.{image_format}"
            write_image(
                folder / f"{side}_{k:03d}.{image_format}", image, image_format, jpeg_quality
            )
            poses.append({"file": file, **pose})
            for box, class_name in zip(boxes, [name, *(c for _, c in around)], strict=True):
                if box is not None:
                    truth.append({"file": file, "class_name": class_name, "x1": box[0], "y1": box[1],
                                  "x2": box[2], "y2": box[3], "width": width, "height": height})
            done += 1
            if progress is not None:
                progress(done, total)
    pd.DataFrame(poses, columns=list(POSE_COLUMNS)).to_csv(session.poses_csv, index=False)
    pd.DataFrame(truth, columns=list(COLUMNS)).to_csv(session.ground_truth_csv, index=False)
    return session


@dataclass(frozen=True)
class _Neighbour:
    """An object standing beside the session's subject: where on the table, how big."""

    subject: Subject
    class_name: str
    angle: float  # radians around the subject, at the first view
    size: float  # longest extent in pixels at the session's zoom, before _MIXED_ZOOM


def _neighbours(subject: Subject, name: str, beside: Sequence[str], copies: int, size: float,
                seed: int, kind: str, sim: SimParams) -> list[_Neighbour]:
    """The known kinds ``beside`` (fresh instances, sized as a session sizes them) and
    ``copies - 1`` more of ``subject`` (its ``size``), spread evenly around it."""
    rng = make_rng(seed, "session", kind, "beside")
    known = [(procedural_subject(k, rng), k) for k in beside]
    start = float(rng.uniform(0.0, 2.0 * math.pi))
    others = [(s, k, object_size(s, rng, sim, sim.session_zoom)) for s, k in known]
    others += [(subject, name, size)] * (copies - 1)
    return [_Neighbour(s, c, start + 2.0 * math.pi * j / len(others), z)
            for j, (s, c, z) in enumerate(others)]


def _place_neighbours(neighbours: Sequence[_Neighbour], subject: Placed, pose: dict, light: Lighting,
                       rng: np.random.Generator, sim: SimParams) -> list[tuple[Placed, str]]:
    """Each neighbour rendered for this view (the camera's azimuth turns their places around
    the subject), beside the subject's placed sprite, inside the image."""
    box = subject.box()
    if box is None or not neighbours:
        return []
    cx, cy = (box[0] + box[2]) / 2.0, (box[1] + box[3]) / 2.0
    turn = math.radians(pose["azimuth_deg"])
    placed = []
    for nb in neighbours:
        size = nb.size * _MIXED_ZOOM
        distance = _MIXED_GAP * (max(box[2] - box[0], box[3] - box[1]) + size) / 2.0
        angle = nb.angle - turn
        center = (cx + distance * math.cos(angle), cy + distance * math.sin(angle))
        view = View(pose["azimuth_deg"], pose["elevation_deg"], float(rng.uniform(0, 360)), "front")
        roll = float(rng.normal(0.0, 6.0))
        sprite, _, _ = render_subject(nb.subject, view, size, light, roll, rng)
        fitted = _fit(warp_sprite(sprite, center, roll, random_tilt(rng, sim)), sim.image_width,
                      sim.image_height)
        if fitted is not None:
            placed.append((fitted, nb.class_name))
    return placed
