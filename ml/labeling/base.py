"""The labelling pipeline every labeler shares: propose -> post-process -> quality flags."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from ml.config import LabelParams
from ml.labeling.postprocess import postprocess
from ml.labeling.quality import image_flags, session_flags
from ml.labeling.types import LabelResult, Proposal, read_bgr

ProgressFn = Callable[[int, int], None]


def finish(path: Path, proposal: Proposal, width: int, height: int,
           params: LabelParams) -> LabelResult:
    """One image's :class:`LabelResult` from its raw proposal (no session-level flags yet)."""
    box = postprocess(proposal.boxes, width, height, params)
    flags = image_flags(proposal.boxes, proposal.confidence, width, height, params,
                        proposal.scores)
    return LabelResult(
        image=Path(path),
        box=box,
        confidence=float(np.clip(proposal.confidence, 0.0, 1.0)),
        raw_boxes=proposal.boxes,
        flags=flags,
        width=width,
        height=height,
        raw_scores=proposal.scores,
    )


class BaseLabeler:
    """Implements :class:`~ml.labeling.types.Labeler` over :meth:`propose` (one image)."""

    name = "base"
    default_merge = "none"  # what ``merge: auto`` means for this labeler

    def __init__(self, params: LabelParams | None = None) -> None:
        params = params or LabelParams()
        if params.merge == "auto":
            params = params.model_copy(update={"merge": self.default_merge})
        self.params = params

    def propose(self, image: np.ndarray, reference: np.ndarray | None) -> Proposal:
        """Raw candidate boxes for one BGR uint8 image (``reference``: the empty work area)."""
        raise NotImplementedError

    def prepare(self, images: Sequence[Path], reference: np.ndarray | None) -> None:
        """Called once per :meth:`label` call before any image (session-level calibration)."""

    def propose_many(
        self, images: Sequence[np.ndarray], reference: np.ndarray | None
    ) -> list[Proposal]:
        """Proposals for several images (a labeler may batch them)."""
        return [self.propose(image, reference) for image in images]

    def label(
        self,
        images: Sequence[Path],
        reference: Path | None = None,
        progress: ProgressFn | None = None,
        batch_size: int = 1,
    ) -> list[LabelResult]:
        """Label ``images`` (one object each); ``reference`` = the empty work area, if any."""
        ref = read_bgr(reference) if reference is not None else None
        paths = [Path(p) for p in images]
        self.prepare(paths, ref)
        results: list[LabelResult] = []
        for start in range(0, len(paths), max(1, batch_size)):
            chunk = paths[start : start + max(1, batch_size)]
            pixels = [read_bgr(p) for p in chunk]
            for path, image, proposal in zip(
                chunk, pixels, self.propose_many(pixels, ref), strict=True
            ):
                h, w = image.shape[:2]
                results.append(finish(path, proposal, w, h, self.params))
            if progress is not None:
                progress(len(results), len(paths))
        return session_flags(results, self.params.area_outlier_factor)
