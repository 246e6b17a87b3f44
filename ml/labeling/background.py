"""Reference-background differencing: the cell photographs its empty work area first
(``empty.png``, same lamp), then every view is compared with it.

A shadow on the paper is the paper's own colour, only darker; an object changes the colour
(chromaticity) or is much darker or brighter than any shadow. Per pixel, with the view ``v`` and
the reference ``r`` (BGR, after exposure/white-balance normalisation):

* chromaticity distance ``d = |v / sum(v) - r / sum(r)|_1`` (normalised rgb, brightness-free);
* brightness ratio ``q = sum(v) / sum(r)``.

Foreground is ``d > chroma_threshold`` or ``q < shadow_min_ratio`` (darker than a shadow gets)
or ``q > highlight_max_ratio`` (a highlight or a bright object). Exposure and white balance
change per view, so the reference is first scaled per channel by the median of ``v / r`` over
the image (the object covers a minority of it), then again over the background found.

Without a reference (``reference=None``, e.g. ETH-80 which has no empty shot) the reference is
estimated from the image itself: the background colour taken from the image's side
margins row by row, then again from everything that is not foreground, then locally
(:func:`estimate_reference`).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ml.config import LabelParams
from ml.labeling.base import BaseLabeler
from ml.labeling.masks import clean, proposal_from_mask, to_work, work_scale
from ml.labeling.postprocess import union
from ml.labeling.types import Proposal, read_bgr
from ml.sampling import evenly_spaced

_EPS = np.float32(3.0)  # grey levels added before dividing (dark-pixel noise)
_SAMPLE_STEP = 3  # pixel stride of the median estimates
_BORDER_FRAC = 0.08  # side margins the reference estimate starts from
_LOCAL_SIGMA_FRAC = 0.04  # blur of the local backdrop estimate, share of the short side
_CALIBRATION_VIEWS = 12  # views of a session the shadow floor is calibrated on
_SHADOW_TO_OBJECT = 0.6  # neutral dark area / coloured area that says "dark shadows"
_DARKEST_SHADOW = 0.25  # median ratio below which the neutral dark pixels are object
_SHADOW_SAME_SIDE = 0.7  # resultant length of the shadow directions over the views


def _median_gain(view: np.ndarray, ref: np.ndarray, keep: np.ndarray | None) -> np.ndarray:
    """Per-channel median of ``view / ref`` over the pixels in ``keep`` (all when None)."""
    v = view[::_SAMPLE_STEP, ::_SAMPLE_STEP].reshape(-1, 3)
    r = ref[::_SAMPLE_STEP, ::_SAMPLE_STEP].reshape(-1, 3)
    if keep is not None:
        k = keep[::_SAMPLE_STEP, ::_SAMPLE_STEP].reshape(-1)
        if k.sum() >= 50:
            v, r = v[k], r[k]
    return np.median(v / r, axis=0).astype(np.float32)


def difference(view: np.ndarray, ref: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(chromaticity L1 distance, brightness ratio) of float32 BGR ``view`` against ``ref``.

    Works on split channels (reductions over the colour axis are slow in numpy)."""
    vb, vg, vr = cv2.split(view)
    rb, rg, rr = cv2.split(ref)
    sv = vb + vg + vr
    sr = rb + rg + rr
    iv = np.float32(1.0) / sv
    ir = np.float32(1.0) / sr
    chroma = np.abs(vb * iv - rb * ir)
    chroma += np.abs(vg * iv - rg * ir)
    chroma += np.abs(vr * iv - rr * ir)
    return chroma, sv * ir


def foreground(
    view: np.ndarray, ref: np.ndarray, params: LabelParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(mask, chroma distance, brightness ratio) of float32 ``view`` vs. normalised ``ref``."""
    chroma, ratio = difference(view, ref)
    mask = (
        (chroma > params.chroma_threshold)
        | (ratio < params.shadow_min_ratio)
        | (ratio > params.highlight_max_ratio)
    )
    return mask, chroma, ratio


def reference_gain(view: np.ndarray, ref: np.ndarray, params: LabelParams) -> np.ndarray:
    """Per-channel gains that bring ``ref`` to ``view``'s exposure and white balance: the
    median of ``view / ref`` over the whole image, then again over the background it found."""
    gain = _median_gain(view, ref, None)
    mask, _, _ = foreground(view, ref * gain, params)
    return gain * _median_gain(view, ref * gain, ~mask)


def normalise_reference(view: np.ndarray, ref: np.ndarray, params: LabelParams) -> np.ndarray:
    """``ref`` scaled per channel to ``view``'s exposure and white balance."""
    return ref * reference_gain(view, ref, params)


def _row_profile(view: np.ndarray, keep: np.ndarray) -> np.ndarray:
    """(H, 1, 3) per-row median colour of ``view`` over the pixels in ``keep`` (rows with fewer
    than 3 kept pixels interpolated from their neighbours), lightly smoothed down the image."""
    h = view.shape[0]
    counts = keep.sum(axis=1)
    good = counts >= 3
    # Row medians without nanmedian (slow): NaN sorts last, so the median of the kept pixels
    # sits at index count // 2 of each sorted row.
    ordered = np.sort(np.where(keep[..., None], view, np.float32(np.nan)), axis=1)
    index = np.broadcast_to((np.maximum(counts, 1) // 2)[:, None, None], (h, 1, 3))
    rows = np.take_along_axis(ordered, index, axis=1)[:, 0, :].astype(np.float32)
    rows[~good] = np.nan
    if not good.any():
        rows[:] = np.median(view.reshape(-1, 3), axis=0)
    elif not good.all():
        ys = np.arange(h)
        for c in range(3):
            rows[:, c] = np.interp(ys, ys[good], rows[good, c])
    rows = cv2.GaussianBlur(rows[:, None, :], (1, 0), sigmaX=0.1, sigmaY=1.5)
    return rows.reshape(h, 1, 3)


def estimate_reference(view: np.ndarray, params: LabelParams) -> np.ndarray:
    """An "empty work area" for a float32 BGR ``view`` that has none (ETH-80, a folder of
    pictures): the backdrop's colour row by row, first from the left and right image margins
    (``_BORDER_FRAC`` of the width), then again from every pixel of the row that passes as
    background; finally, wherever background pixels lie near, their local (Gaussian-weighted)
    mean, which follows a curved fold or a spotlight that rows cannot. Rows, because a plain
    backdrop mostly changes from top to bottom (a cloth's fold running across, the light
    falling off); the object must leave the side margins free. (A separable row x column
    model was tried and did no better on ETH-80; the local step lifted ETH-80's share of
    views with IoU >= 0.8 from 0.94 to 0.99.)
    """
    h, w = view.shape[:2]
    b = max(2, round(_BORDER_FRAC * w))
    sides = np.zeros((h, w), dtype=bool)
    sides[:, :b] = True
    sides[:, -b:] = True
    ref = np.broadcast_to(_row_profile(view, sides), view.shape)
    mask, _, _ = foreground(view, ref, _estimated(params))
    keep = ~cv2.dilate(mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    rows = np.ascontiguousarray(np.broadcast_to(_row_profile(view, keep), view.shape))
    # Then a local estimate where there is background nearby (a curved fold, a spotlight):
    # normalised convolution of the background pixels, the row model elsewhere.
    sigma = _LOCAL_SIGMA_FRAC * min(h, w)
    weight = cv2.GaussianBlur(keep.astype(np.float32), (0, 0), sigma)
    local = cv2.GaussianBlur(view * keep[..., None], (0, 0), sigma)
    trust = np.clip(weight / 0.5, 0.0, 1.0)[..., None]
    local = local / np.maximum(weight, 1e-3)[..., None]
    return (trust * local + (1.0 - trust) * rows).astype(np.float32)


def _estimated(params: LabelParams) -> LabelParams:
    """The thresholds that apply against an estimated reference (looser: it is less exact)."""
    return params.model_copy(update={
        "chroma_threshold": params.estimated_chroma_threshold,
        "highlight_max_ratio": params.estimated_highlight_max_ratio,
    })


def session_shadow_floor(views, reference, params: LabelParams, work_reference) -> float:
    """The brightness-ratio floor for one capture session (the lamp rides with the camera, so
    all its views share the shadows' darkness).

    In each view, coloured foreground ``C`` (chromaticity differs) and neutral dark pixels ``N``
    (paper chromaticity, ratio below ``shadow_min_ratio``) are counted. The floor drops to the
    median ratio of ``N`` minus ``shadow_floor_margin`` (never below 0.1) when, in most views,
    the object is coloured (``C`` >= 0.5 % of the image) and ``N`` >= 0.6 x ``C``, and
    ``N``'s median ratio is that of a shadow (>= 0.25; darker is the object's own dark part),
    and ``N`` lies on the same side of ``C`` in the views (a shadow keeps its direction, the
    object's dark parts turn with it). Otherwise it stays. A dark neutral object part in a
    session calibrated down is lost with the shadow: the price of the lower floor.
    """
    heavy, ratios, offsets = 0, [], []
    for image in views:
        h, w = image.shape[:2]
        scale = work_scale(w, h, params.work_size)
        view = to_work(image, scale).astype(np.float32) + _EPS
        _, work_ref = work_reference(reference, image.shape, scale)
        chroma, ratio = difference(view, work_ref * reference_gain(view, work_ref, params))
        coloured = chroma > params.chroma_threshold
        neutral_dark = ~coloured & (ratio < params.shadow_min_ratio)
        c, n = int(coloured.sum()), int(neutral_dark.sum())
        if c >= 0.005 * coloured.size and n >= _SHADOW_TO_OBJECT * c:
            heavy += 1
            ratios.append(ratio[neutral_dark])
            cy, cx = np.argwhere(coloured).mean(axis=0)
            ny, nx = np.argwhere(neutral_dark).mean(axis=0)
            offset = np.array([nx - cx, ny - cy])
            offsets.append(offset / (np.linalg.norm(offset) + 1e-9))
    if not views or heavy * 2 <= len(views):
        return params.shadow_min_ratio
    # A shadow lies on the same side of the object in every view (the lamp rides with the
    # camera); dark parts of the object itself turn with it.
    if float(np.linalg.norm(np.mean(offsets, axis=0))) < _SHADOW_SAME_SIDE:
        return params.shadow_min_ratio
    median = float(np.median(np.concatenate(ratios)))
    if median < _DARKEST_SHADOW:  # that dark: the object itself (a dark part), not its shadow
        return params.shadow_min_ratio
    return max(0.1, min(params.shadow_min_ratio, median - params.shadow_floor_margin))


class BackgroundLabeler(BaseLabeler):
    """Difference against the empty work area in chromaticity + brightness ratio.

    The mask is found at ``work_size``; with ``refine`` the boxes are then redone at full
    resolution inside a crop around them (same thresholds), which costs little and gains the
    pixels the working size rounds away.
    """

    name = "background"
    default_merge = "cluster"  # pieces of one object (a thin shaft's fragments) join up

    def __init__(self, params: LabelParams | None = None) -> None:
        super().__init__(params)
        self._cache: dict[tuple, np.ndarray] = {}
        self._session = self.params  # params with the session's shadow floor
        self.shadow_floor = self.params.shadow_min_ratio

    def prepare(self, images, reference) -> None:
        """With ``shadow_floor: session``, lower the shadow floor when this session's shadows
        are darker than ``shadow_min_ratio`` (see :func:`session_shadow_floor`)."""
        floor = self.params.shadow_min_ratio
        if reference is not None and self.params.shadow_floor == "session" and images:
            floor = session_shadow_floor(
                [read_bgr(p) for p in evenly_spaced(images, _CALIBRATION_VIEWS)], reference,
                self.params, self._reference)
        self.shadow_floor = floor
        self._session = self.params.model_copy(update={"shadow_min_ratio": floor})

    def _reference(self, reference: np.ndarray, shape: tuple[int, ...], scale: float):
        """(full-size float32 reference, working-size one), computed once per reference."""
        key = (id(reference), shape[:2], scale)
        if key not in self._cache:
            ref = reference
            if ref.shape[:2] != shape[:2]:
                ref = cv2.resize(ref, (shape[1], shape[0]), interpolation=cv2.INTER_AREA)
            full = ref.astype(np.float32) + _EPS
            self._cache = {key: (full, to_work(ref, scale).astype(np.float32) + _EPS)}
        return self._cache[key]

    def propose(self, image: np.ndarray, reference: np.ndarray | None) -> Proposal:
        p = self._session
        h, w = image.shape[:2]
        scale = work_scale(w, h, p.work_size)
        view = to_work(image, scale).astype(np.float32) + _EPS
        if reference is None:
            p = _estimated(self.params)
            ref = estimate_reference(view, self.params)
            full_ref, gain = None, None
        else:
            full_ref, work_ref = self._reference(reference, image.shape, scale)
            gain = reference_gain(view, work_ref, p)
            ref = work_ref * gain
        mask, _, _ = foreground(view, ref, p)
        coarse = proposal_from_mask(clean(mask, p.morph_open_px, p.morph_close_px), scale, w, h, p)
        if not p.refine or scale >= 1.0 or not coarse.boxes:
            return coarse
        # Full resolution inside a crop around the coarse boxes.
        pad = math.ceil((p.morph_close_px + 2) / scale)
        x1, y1, x2, y2 = union(coarse.boxes)
        x1, y1, x2, y2 = max(0, x1 - pad), max(0, y1 - pad), min(w, x2 + pad), min(h, y2 + pad)
        crop = image[y1:y2, x1:x2].astype(np.float32) + _EPS
        if full_ref is None:
            ref_crop = cv2.resize(ref, (w, h), interpolation=cv2.INTER_LINEAR)[y1:y2, x1:x2]
        else:
            ref_crop = full_ref[y1:y2, x1:x2] * gain
        fine, _, _ = foreground(crop, ref_crop, p)
        close = max(1, round(p.morph_close_px / scale)) | 1
        fine = clean(fine, p.morph_open_px, close)
        refined = proposal_from_mask(fine, 1.0, w, h, p, offset=(x1, y1))
        return refined if refined.boxes else coarse
