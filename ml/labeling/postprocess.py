"""Post-processing as in the paper (Sect. 5): merge the boxes of a single-object image into one,
add some slack, clip to the image.

The learned labeler often returns several boxes for parts of one object or misses a sliver of
it; the paper merges them and enlarges the result "by a few pixels on each side".
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from ml.config import LabelParams
from ml.labeling.types import Box


def union(boxes: Sequence[Box]) -> Box:
    """The smallest box holding all ``boxes`` (at least one)."""
    if not boxes:
        raise ValueError("union of no boxes")
    return (
        min(b[0] for b in boxes),
        min(b[1] for b in boxes),
        max(b[2] for b in boxes),
        max(b[3] for b in boxes),
    )


def _near(a: Box, b: Box, gap: int) -> bool:
    """True when ``a`` and ``b`` overlap or are at most ``gap`` pixels apart (both axes)."""
    return (
        a[0] - gap < b[2] and b[0] - gap < a[2] and a[1] - gap < b[3] and b[1] - gap < a[3]
    )


def clusters(boxes: Sequence[Box], gap: int) -> list[list[int]]:
    """Indices of ``boxes`` grouped into clusters: boxes closer than ``gap`` px (transitively)
    share one. Clusters come in order of their first box, so ``boxes[0]``'s cluster is first."""
    n = len(boxes)
    parent = list(range(n))

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    for i in range(n):
        for j in range(i + 1, n):
            if _near(boxes[i], boxes[j], gap):
                parent[find(j)] = find(i)
    groups: dict[int, list[int]] = {}
    for i in range(n):
        groups.setdefault(find(i), []).append(i)
    return sorted(groups.values(), key=lambda g: g[0])


def merge(boxes: Sequence[Box], mode: str, gap: int) -> Box | None:
    """One box from the candidates (best first): ``all`` = their union (the paper's merge),
    ``cluster`` = the union of the best box's cluster, ``none`` = the best box. (``auto`` is
    resolved by each labeler; here it means ``all``.)"""
    if not boxes:
        return None
    if mode in ("all", "auto"):
        return union(boxes)
    if mode == "cluster":
        return union([boxes[i] for i in clusters(boxes, gap)[0]])
    if mode == "none":
        return tuple(boxes[0])
    raise ValueError(f"merge must be 'all', 'cluster' or 'none', got {mode!r}")


def add_slack(box: Box, px: int, pct: float) -> Box:
    """``box`` grown by ``px`` pixels plus ``pct`` of its width (height) on each side; the
    fractional part is rounded up so that some slack is never lost."""
    x1, y1, x2, y2 = box
    dx = px + math.ceil(pct * (x2 - x1) - 1e-9)
    dy = px + math.ceil(pct * (y2 - y1) - 1e-9)
    return (x1 - dx, y1 - dy, x2 + dx, y2 + dy)


def clip(box: Box, width: int, height: int) -> Box | None:
    """``box`` cut to the image (x2/y2 exclusive); None when nothing is left."""
    x1, y1, x2, y2 = max(0, box[0]), max(0, box[1]), min(width, box[2]), min(height, box[3])
    if x2 <= x1 or y2 <= y1:
        return None
    return (x1, y1, x2, y2)


def postprocess(boxes: Sequence[Box], width: int, height: int, params: LabelParams) -> Box | None:
    """Merge (``params.merge``), add slack (``slack_px``, ``slack_pct``), clip to the image."""
    merged = merge(boxes, params.merge, params.cluster_gap_px)
    if merged is None:
        return None
    return clip(add_slack(merged, params.slack_px, params.slack_pct), width, height)
