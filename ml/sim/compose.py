"""Placing sprites in the image: pose warp, soft cast shadows, compositing and true boxes.

Boxes are (x1, y1, x2, y2) in pixels with x2/y2 exclusive: the tight box of the object's
visible alpha (> 0.5) in the final image (after occlusion and the camera's blur).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ml.sim.lighting import Lighting
from ml.sim.objects import Sprite


@dataclass
class Placed:
    """A warped sprite: premultiplied colour (h, w, 3) and alpha (h, w) whose top-left pixel
    sits at image pixel (x0, y0); it may hang over the image border."""

    x0: int
    y0: int
    color: np.ndarray
    alpha: np.ndarray
    height_px: float

    def moved(self, x0: int, y0: int) -> Placed:
        """The same sprite with its top-left at (x0, y0)."""
        return Placed(x0, y0, self.color, self.alpha, self.height_px)

    def local_box(self) -> tuple[int, int, int, int] | None:
        """Tight box of alpha > 0.5 in sprite pixels (x2/y2 exclusive), None when empty."""
        return mask_box(self.alpha > 0.5)

    def box(self) -> tuple[int, int, int, int] | None:
        """:meth:`local_box` in image pixels."""
        b = self.local_box()
        return (
            None if b is None else (b[0] + self.x0, b[1] + self.y0, b[2] + self.x0, b[3] + self.y0)
        )


def mask_box(mask: np.ndarray) -> tuple[int, int, int, int] | None:
    """Tight (x1, y1, x2, y2) box of a boolean mask, x2/y2 exclusive; None when empty."""
    cols = np.flatnonzero(mask.any(axis=0))
    if cols.size == 0:
        return None
    rows = np.flatnonzero(mask.any(axis=1))
    return int(cols[0]), int(rows[0]), int(cols[-1]) + 1, int(rows[-1]) + 1


def box_iou(a, b) -> float:
    """IoU of two (x1, y1, x2, y2) boxes."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = iw * ih
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return inter / union if union > 0 else 0.0


def box_overlap_small(a, b) -> float:
    """Intersection over the smaller box's area (1.0: one box inside the other)."""
    iw = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    ih = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    small = min((a[2] - a[0]) * (a[3] - a[1]), (b[2] - b[0]) * (b[3] - b[1]))
    return iw * ih / small if small > 0 else 0.0


def warp_sprite(
    sprite: Sprite, center: tuple[float, float], roll_deg: float, tilt: tuple[float, float]
) -> Placed:
    """Rotate ``sprite`` by ``roll_deg`` (counter-clockwise), keystone it by ``tilt`` (kx, ky,
    relative strengths) and put its origin at image point ``center``."""
    h, w = sprite.alpha.shape
    ox, oy = sprite.origin
    size = max(h, w)
    rot = np.eye(3)
    rot[:2] = cv2.getRotationMatrix2D((0.0, 0.0), roll_deg, 1.0)
    keystone = np.array([[1, 0, 0], [0, 1, 0], [tilt[0] / size, tilt[1] / size, 1.0]])
    to_origin = np.array([[1, 0, -ox], [0, 1, -oy], [0, 0, 1.0]])
    m = keystone @ rot @ to_origin
    corners = np.array([[0, 0, 1], [w, 0, 1], [0, h, 1], [w, h, 1]], dtype=np.float64).T
    proj = m @ corners
    proj = proj[:2] / proj[2]
    x0, y0 = np.floor(proj.min(axis=1)).astype(int) - 1
    x1, y1 = np.ceil(proj.max(axis=1)).astype(int) + 1
    frac_x, frac_y = center[0] - math.floor(center[0]), center[1] - math.floor(center[1])
    shift = np.array([[1, 0, frac_x - x0], [0, 1, frac_y - y0], [0, 0, 1.0]])
    rgba = np.dstack([sprite.color, sprite.alpha])
    out = cv2.warpPerspective(
        rgba,
        shift @ m,
        (int(x1 - x0) + 1, int(y1 - y0) + 1),
        flags=cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_CONSTANT,
        borderValue=(0, 0, 0, 0),
    )
    return Placed(
        int(math.floor(center[0])) + int(x0),
        int(math.floor(center[1])) + int(y0),
        out[..., :3].copy(),
        np.clip(out[..., 3], 0.0, 1.0),
        sprite.height_px,
    )


def _clip(x0: int, y0: int, h: int, w: int, height: int, width: int):
    """Overlap of a (h, w) patch at (x0, y0) with the image: (image slices, patch slices)."""
    ix0, iy0 = max(0, x0), max(0, y0)
    ix1, iy1 = min(width, x0 + w), min(height, y0 + h)
    if ix1 <= ix0 or iy1 <= iy0:
        return None
    return (
        (slice(iy0, iy1), slice(ix0, ix1)),
        (slice(iy0 - y0, iy1 - y0), slice(ix0 - x0, ix1 - x0)),
    )


def add_shadow(
    shadow: np.ndarray,
    placed: Placed,
    light: Lighting,
    softness_px: float,
    size_px: float,
) -> None:
    """Max-accumulate ``placed``'s shadow into the (H, W) float32 map ``shadow`` (0..1).

    Cast shadow: the silhouette swept along the lamp's opposite direction by the object's
    height / tan(lamp elevation); each step of the sweep is blurred by ``softness_px`` plus
    ``light.penumbra`` x its distance, so the shadow is crisp where it leaves the object and
    soft at its far end (a lamp of finite size). Plus a tight dark contact shadow. The cast
    part is computed at half resolution.
    """
    vec = light.shadow_vector(placed.height_px * 0.75)
    length = float(np.hypot(*vec))
    penumbra = light.penumbra
    contact_sigma = max(1.0, 0.02 * size_px)
    pad = int(math.ceil(length * (1 + 3 * penumbra) + 3 * softness_px + 6)) // 2 * 2 + 2
    h, w = placed.alpha.shape
    a = cv2.copyMakeBorder(placed.alpha, pad, pad, pad, pad, cv2.BORDER_CONSTANT, value=0)
    big = (a.shape[1], a.shape[0])
    small = cv2.resize(a, ((big[0] + 1) // 2, (big[1] + 1) // 2), interpolation=cv2.INTER_AREA)
    steps = int(min(8, max(2, math.ceil(length / 8.0))))
    cast = np.zeros_like(small)
    for k in range(steps + 1):
        t = vec * k / steps / 2.0
        m = np.array([[1, 0, t[0]], [0, 1, t[1]]], dtype=np.float64)
        step = cv2.warpAffine(small, m, (small.shape[1], small.shape[0]))
        sigma = (softness_px + penumbra * length * k / steps) / 2.0
        if sigma > 0.3:
            step = cv2.GaussianBlur(step, (0, 0), sigma)
        np.maximum(cast, step, out=cast)
    cast = cv2.resize(cast, big, interpolation=cv2.INTER_LINEAR)
    m = np.array([[1, 0, vec[0] * 0.06], [0, 1, vec[1] * 0.06]], dtype=np.float64)
    contact = cv2.GaussianBlur(cv2.warpAffine(a, m, big), (0, 0), contact_sigma)
    total = np.maximum(0.85 * cast, np.clip(contact * 1.2, 0, 1))
    region = _clip(placed.x0 - pad, placed.y0 - pad, h + 2 * pad, w + 2 * pad, *shadow.shape)
    if region is not None:
        img_s, patch_s = region
        np.maximum(shadow[img_s], total[patch_s], out=shadow[img_s])


def composite(
    background: np.ndarray, illum: np.ndarray, gain: np.ndarray, placed: list[Placed]
) -> np.ndarray:
    """Lay the sprites over ``background`` (H, W, 3) in order (the last is on top).

    A sprite's lit colour is scaled by ``illum`` (H, W) and the scene ``gain`` (3,) (lamp colour
    x exposure) at its pixels. Returns a new (H, W, 3) float32 image.
    """
    out = background.copy()
    height, width = illum.shape
    for p in placed:
        region = _clip(p.x0, p.y0, *p.alpha.shape, height, width)
        if region is None:
            continue
        img_s, patch_s = region
        a = p.alpha[patch_s][..., None]
        lit = p.color[patch_s] * illum[img_s][..., None] * gain
        out[img_s] = out[img_s] * (1.0 - a) + lit
    return out


def visible_boxes(
    placed: list[Placed], height: int, width: int, blur_sigma: float
) -> list[tuple[int, int, int, int] | None]:
    """True boxes: alpha of each sprite minus what later sprites cover, blurred like the photo,
    thresholded at 0.5, clipped to the image."""
    boxes = []
    pad = int(math.ceil(3 * blur_sigma)) + 1
    for i, p in enumerate(placed):
        h, w = p.alpha.shape
        x0, y0 = max(0, p.x0 - pad), max(0, p.y0 - pad)
        x1, y1 = min(width, p.x0 + w + pad), min(height, p.y0 + h + pad)
        if x1 <= x0 or y1 <= y0:
            boxes.append(None)
            continue
        vis = np.zeros((y1 - y0, x1 - x0), dtype=np.float32)
        for k, q in enumerate(placed[i:]):
            reg = _clip(q.x0 - x0, q.y0 - y0, *q.alpha.shape, y1 - y0, x1 - x0)
            if reg is None:
                continue
            if k == 0:
                vis[reg[0]] = q.alpha[reg[1]]
            else:
                vis[reg[0]] *= 1.0 - q.alpha[reg[1]]
        if blur_sigma > 0.05:
            vis = cv2.GaussianBlur(vis, (0, 0), blur_sigma)
        b = mask_box(vis > 0.5)
        boxes.append(None if b is None else (b[0] + x0, b[1] + y0, b[2] + x0, b[3] + y0))
    return boxes
