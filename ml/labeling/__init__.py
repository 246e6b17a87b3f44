"""Automatic labelling of a new object's capture session (paper Sect. 5): one box per image.

Pure library (no Prefect). Three labelers behind one interface
(:class:`~ml.labeling.types.Labeler`: ``label(images, reference=None) -> list[LabelResult]``):

- ``classical`` (:class:`ClassicalLabeler`): threshold (``threshold_local`` / Otsu) of the
  distance to the backdrop colour + ``cv2.morphologyEx`` + largest component: the paper's first
  attempt, the baseline.
- ``background`` (:class:`BackgroundLabeler`, the default): difference against the empty work
  area (``empty.png``) in chromaticity + brightness ratio, so shadows are not object.
- ``learned`` (:class:`LearnedLabeler`): a one-class Faster R-CNN ("object") initialised from
  the base model (:func:`train_learned_labeler`, registered by :func:`register_labeler`).

Every labeler post-processes as the paper (merge, slack, clip: :mod:`~ml.labeling.postprocess`)
and flags doubtful images (:mod:`~ml.labeling.quality`, :func:`split_flagged`);
:func:`contact_sheet` draws them; :func:`write_boxes_csv` writes ``boxes.csv``;
:func:`box_quality` scores them against true boxes.
"""

from ml.labeling.background import BackgroundLabeler, estimate_reference
from ml.labeling.base import BaseLabeler
from ml.labeling.classical import ClassicalLabeler
from ml.labeling.factory import LABELERS, make_labeler
from ml.labeling.io import (
    BOXES_COLUMNS,
    find_images,
    manifest_rows,
    results_frame,
    write_boxes_csv,
)
from ml.labeling.metrics import BoxQuality, box_quality, iou, summarise
from ml.labeling.postprocess import add_slack, clip, clusters, merge, postprocess, union
from ml.labeling.quality import image_flags, session_flags, split_flagged
from ml.labeling.sheet import contact_sheet, sheet_size
from ml.labeling.types import (
    AREA_OUTLIER,
    FLAGS,
    LOW_CONFIDENCE,
    NO_OBJECT,
    SEVERAL_OBJECTS,
    TOUCHES_BORDER,
    Box,
    ImageReadError,
    Labeler,
    LabelResult,
    Proposal,
)

__all__ = [
    "AREA_OUTLIER",
    "BOXES_COLUMNS",
    "FLAGS",
    "LABELERS",
    "LOW_CONFIDENCE",
    "NO_OBJECT",
    "SEVERAL_OBJECTS",
    "TOUCHES_BORDER",
    "BackgroundLabeler",
    "BaseLabeler",
    "Box",
    "BoxQuality",
    "ClassicalLabeler",
    "ImageReadError",
    "LabelResult",
    "Labeler",
    "Proposal",
    "add_slack",
    "box_quality",
    "clip",
    "clusters",
    "contact_sheet",
    "estimate_reference",
    "find_images",
    "image_flags",
    "iou",
    "make_labeler",
    "manifest_rows",
    "merge",
    "postprocess",
    "results_frame",
    "session_flags",
    "sheet_size",
    "split_flagged",
    "summarise",
    "union",
    "write_boxes_csv",
]


def __getattr__(name: str):
    """The learned labeler's names load torch only when asked for."""
    if name in ("LearnedLabeler", "train_learned_labeler", "labeler_from_base",
                "relabel_as_object", "LabelerTraining", "OBJECT"):
        from ml.labeling import learned

        return getattr(learned, name)
    if name in ("register_labeler", "LABELER_MODEL_NAME"):
        from ml.labeling import registry

        return getattr(registry, name)
    raise AttributeError(f"module 'ml.labeling' has no attribute {name!r}")
