"""What every labeler returns, and the one interface they share.

Boxes are ``(x1, y1, x2, y2)`` integer pixels with x2/y2 exclusive (the dataset's convention).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Protocol, runtime_checkable

import cv2
import numpy as np

Box = tuple[int, int, int, int]

# Quality-control flags (the manifest's ``flags`` column joins them with ";").
NO_OBJECT = "no_object"
SEVERAL_OBJECTS = "several_objects"
TOUCHES_BORDER = "touches_border"
LOW_CONFIDENCE = "low_confidence"
AREA_OUTLIER = "area_outlier"
FLAGS: tuple[str, ...] = (NO_OBJECT, SEVERAL_OBJECTS, TOUCHES_BORDER, LOW_CONFIDENCE, AREA_OUTLIER)


@dataclass(frozen=True)
class Proposal:
    """A labeler's raw answer for one image, before post-processing and quality control.

    ``boxes`` best first (largest component / highest score), ``scores`` parallel to them.
    """

    boxes: tuple[Box, ...]
    scores: tuple[float, ...]
    confidence: float  # in [0, 1]: how sure the labeler is that the boxes are the object


@dataclass(frozen=True)
class LabelResult:
    """One labelled image.

    Attributes:
        image: the image file.
        box: the final box (merged, slack added, clipped), or None when no object was found.
        confidence: in [0, 1].
        raw_boxes: the labeler's candidate boxes before post-processing, best first.
        flags: quality-control flags (see :data:`FLAGS`); empty when the label looks fine.
        width / height: the image size in pixels.
        extra_boxes: further boxes of the new object (copies of it) in a resolved mixed capture
            (:mod:`ml.labeling.mixed`); empty for a single-object view.
        known_objects: ``(box, class name)`` of the known objects the champion recognised
            beside it in a mixed capture: labelled as theirs, never as the new object.
    """

    image: Path
    box: Box | None
    confidence: float
    raw_boxes: tuple[Box, ...] = ()
    flags: tuple[str, ...] = ()
    width: int = 0
    height: int = 0
    raw_scores: tuple[float, ...] = field(default=(), compare=False)
    extra_boxes: tuple[Box, ...] = ()
    known_objects: tuple[tuple[Box, str], ...] = ()

    @property
    def boxes(self) -> tuple[Box, ...]:
        """Every box of the new object in the image: ``box`` first, then ``extra_boxes``."""
        return () if self.box is None else (self.box, *self.extra_boxes)

    @property
    def ok(self) -> bool:
        """True when no quality flag was raised."""
        return not self.flags

    @property
    def raw_box(self) -> Box | None:
        """The best raw candidate: the answer without post-processing."""
        return self.raw_boxes[0] if self.raw_boxes else None

    @property
    def flags_text(self) -> str:
        """The flags joined by ";" (the manifest's ``flags`` column)."""
        return ";".join(self.flags)


@runtime_checkable
class Labeler(Protocol):
    """Images -> one box per image + confidence + flags.

    ``reference`` is the empty work area photographed before the object was placed (the
    capture session's ``empty.png``); labelers that do not need it ignore it.
    """

    name: str

    def label(self, images: Sequence[Path], reference: Path | None = None) -> list[LabelResult]:
        ...


class ImageReadError(ValueError):
    """An image file is missing or cannot be decoded."""


def read_bgr(path: str | Path) -> np.ndarray:
    """The image at ``path`` as BGR uint8 H x W x 3 (grey and alpha images converted)."""
    image = cv2.imread(str(path), cv2.IMREAD_UNCHANGED)
    if image is None:
        raise ImageReadError(f"{path}: not a readable image")
    if image.dtype != np.uint8:
        image = cv2.convertScaleAbs(image, alpha=255.0 / max(float(image.max()), 1.0))
    if image.ndim == 2:
        return cv2.cvtColor(image, cv2.COLOR_GRAY2BGR)
    if image.shape[2] == 4:
        return cv2.cvtColor(image, cv2.COLOR_BGRA2BGR)
    return image
