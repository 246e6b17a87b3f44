"""Does the edge runtime reproduce the torch model? Detection lists compared one to one.

Used by the export task (on a few calibration images), the tests and the benchmark. Pure numpy:
detections are ``(boxes [n, 4], labels [n], scores [n])`` per image.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

Dets = tuple[np.ndarray, np.ndarray, np.ndarray]  # boxes [n, 4], labels [n], scores [n]


def iou_matrix(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise IoU ``[len(a), len(b)]`` of xyxy boxes."""
    lt = np.maximum(a[:, None, :2], b[None, :, :2])
    rb = np.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = np.prod(np.clip(rb - lt, 0, None), axis=2)
    area_a = np.prod(a[:, 2:] - a[:, :2], axis=1)
    area_b = np.prod(b[:, 2:] - b[:, :2], axis=1)
    return inter / np.maximum(area_a[:, None] + area_b[None, :] - inter, 1e-12)


def _match_image(ref: Dets, cand: Dets, iou_min: float, score_tol: float) -> tuple[int, list, float, float]:
    """Greedy one-to-one matching of one image; (matched, unmatched ref scores, min IoU, max dscore)."""
    (rb, rl, rs), (cb, cl, cs) = ref, cand
    used = np.zeros(len(cb), dtype=bool)
    ious = iou_matrix(rb, cb) if len(rb) and len(cb) else np.zeros((len(rb), len(cb)))
    matched, unmatched, min_iou, max_ds = 0, [], 1.0, 0.0
    for i in np.argsort(-rs, kind="stable"):
        ok = (~used) & (cl == rl[i]) & (ious[i] >= iou_min) & (np.abs(cs - rs[i]) <= score_tol)
        if not ok.any():
            unmatched.append(float(rs[i]))
            continue
        j = int(np.argmax(np.where(ok, ious[i], -1.0)))
        used[j] = True
        matched += 1
        min_iou, max_ds = min(min_iou, float(ious[i, j])), max(max_ds, abs(float(cs[j] - rs[i])))
    return matched, unmatched, min_iou, max_ds


def match_report(reference: Sequence[Dets], candidate: Sequence[Dets], *, iou_min: float = 0.99,
                 score_tol: float = 1e-3) -> dict:
    """How many ``reference`` detections ``candidate`` reproduces (same label, IoU >= ``iou_min``,
    score within ``score_tol``), over all images.

    Returns ``{"n_reference", "n_candidate", "matched", "unmatched_scores", "min_iou",
    "max_score_diff", "match_rate"}``. A detection sitting at a cut-off (score threshold, NMS tie,
    the per-image cap) may legitimately flip; ``unmatched_scores`` shows where the misses are.
    """
    if len(reference) != len(candidate):
        raise ValueError(f"{len(reference)} reference images, {len(candidate)} candidate images")
    matched, unmatched, min_iou, max_ds = 0, [], 1.0, 0.0
    for ref, cand in zip(reference, candidate, strict=True):
        m, u, mi, ds = _match_image(ref, cand, iou_min, score_tol)
        matched, min_iou, max_ds = matched + m, min(min_iou, mi), max(max_ds, ds)
        unmatched += u
    n_ref = sum(len(r[2]) for r in reference)
    return {"n_reference": n_ref, "n_candidate": sum(len(c[2]) for c in candidate), "matched": matched,
            "unmatched_scores": sorted(unmatched, reverse=True), "min_iou": min_iou,
            "max_score_diff": max_ds, "match_rate": matched / n_ref if n_ref else 1.0}


def unknown_agreement(reference: Sequence[Dets], reference_unknown: Sequence[np.ndarray],
                      candidate: Sequence[Dets], candidate_unknown: Sequence[np.ndarray],
                      *, iou_min: float = 0.5, min_score: float = 0.0) -> dict:
    """How often ``candidate`` takes the same unknown-object decision as ``reference`` for the
    same detection (``*_unknown``: per image, ``[n]`` bool, what the rule called unknown;
    ``ml.openset.rejection.unknown_mask``).

    Only reference detections scoring at least ``min_score`` count (``objreg detect`` writes
    those at the operating score). Each is paired greedily (best score first) with the unused candidate
    detection of its label that overlaps it most (IoU >= ``iou_min``); one without a partner
    counts as a disagreement. Returns ``{"n_reference", "paired", "agree", "agree_rate",
    "reference_unknown", "candidate_unknown"}`` (the last two: unknown decisions among the
    paired detections).
    """
    paired = agree = ref_unknown = cand_unknown = 0
    for (rb, rl, rs), ru, (cb, cl, _), cu in zip(reference, reference_unknown, candidate,
                                                 candidate_unknown, strict=True):
        used = np.zeros(len(cb), dtype=bool)
        ious = iou_matrix(rb, cb) if len(rb) and len(cb) else np.zeros((len(rb), len(cb)))
        for i in np.argsort(-rs, kind="stable"):
            if rs[i] < min_score:
                break
            ok = (~used) & (cl == rl[i]) & (ious[i] >= iou_min)
            if not ok.any():
                continue
            j = int(np.argmax(np.where(ok, ious[i], -1.0)))
            used[j] = True
            paired += 1
            r_unknown, c_unknown = bool(ru[i]), bool(cu[j])
            agree += r_unknown == c_unknown
            ref_unknown += r_unknown
            cand_unknown += c_unknown
    n_ref = sum(int((r[2] >= min_score).sum()) for r in reference)
    return {"n_reference": n_ref, "paired": paired, "agree": agree,
            "agree_rate": agree / n_ref if n_ref else 1.0,
            "reference_unknown": ref_unknown, "candidate_unknown": cand_unknown}
