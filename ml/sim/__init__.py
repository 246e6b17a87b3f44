"""The simulated robot cell: objects on white paper under a lamp, photographed by the robot.

No camera is attached, so the cell is simulated well enough that classical labelling (grey
threshold + morphology, Otsu, local thresholds) struggles with it: soft cast shadows, lamp
gradient, vignetting, a glossy sheen on the paper, highlights on the objects, camera noise,
blur and exposure jitter. Pure library (numpy, OpenCV, pandas); every call is deterministic
for its ``seed`` (byte-identical files on one machine).

Public API:

- :data:`KNOWN_KINDS`, :data:`UNKNOWN_KINDS`: names of the procedural object kinds.
- :func:`render_base_scenes`: multi-object scenes until each class has N boxes.
- :func:`render_unknown_images`: a few photos of each non-fruit "unknown" object.
- :func:`capture_session`: the cell teaching one object (front, flip, back, empty.png,
  poses.csv, ground_truth.csv) -> :class:`CaptureSession`.
- :class:`CutoutLibrary`, :func:`load_eth80`: real cut-outs to composite instead of procedural
  objects (``cutouts=`` of the functions above).

Images are BGR uint8 H x W x 3; boxes are (x1, y1, x2, y2) pixels with x2/y2 exclusive.
"""

from __future__ import annotations

from ml.sim import kinds_fruit, kinds_tools
from ml.sim.cutouts import Cutout, CutoutLibrary, load_eth80
from ml.sim.objects import View, kind_def, render_object, sample_instance
from ml.sim.scenes import COLUMNS, render_base_scenes, render_unknown_images
from ml.sim.session import POSE_COLUMNS, CaptureSession, capture_session

KNOWN_KINDS: tuple[str, ...] = tuple(k.name for k in kinds_fruit.KNOWN)
UNKNOWN_KINDS: tuple[str, ...] = tuple(k.name for k in kinds_tools.UNKNOWN)

__all__ = [
    "COLUMNS",
    "KNOWN_KINDS",
    "POSE_COLUMNS",
    "UNKNOWN_KINDS",
    "CaptureSession",
    "Cutout",
    "CutoutLibrary",
    "View",
    "capture_session",
    "kind_def",
    "load_eth80",
    "render_base_scenes",
    "render_object",
    "render_unknown_images",
    "sample_instance",
]
