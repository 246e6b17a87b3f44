"""One photograph of the work area: paper, lamp, shadows, objects, camera."""

from __future__ import annotations

import numpy as np

from ml.config import SimParams
from ml.sim.camera import develop
from ml.sim.compose import Placed, add_shadow, composite, visible_boxes
from ml.sim.lighting import Lighting, exposure_gain, illumination, paper_radiance, sheen


def photograph(
    placed: list[Placed],
    light: Lighting,
    paper: np.ndarray,
    rng: np.random.Generator,
    sim: SimParams,
) -> tuple[np.ndarray, list[tuple[int, int, int, int] | None]]:
    """Photograph ``placed`` sprites (bottom first) lying on ``paper`` under ``light``.

    ``paper``: (H, W) float32 paper texture (see :func:`~ml.sim.lighting.paper_texture`); an
    empty ``placed`` gives the empty work area. Returns (BGR uint8 H x W x 3, one true box
    (x1, y1, x2, y2), x2/y2 exclusive, per sprite; None for a sprite that ended up invisible).
    """
    height, width = paper.shape
    illum = illumination(light, height, width)
    shadow = np.zeros((height, width), dtype=np.float32)
    softness = sim.shadow_softness * width * light.softness
    for p in placed:
        size = float(max(p.alpha.shape))
        add_shadow(shadow, p, light, softness, size)
    gain = exposure_gain(light)
    lit = np.float32(1.0) - np.float32(sim.shadow_strength) * shadow
    glow = sheen(light, height, width) * illum * lit
    background = paper_radiance(light, paper, illum * lit, glow)
    scene_gain = (np.asarray(light.color) * gain).astype(np.float32)
    radiance = composite(background, illum, scene_gain, placed)
    image, blur = develop(radiance, rng, sim)
    return image, visible_boxes(placed, height, width, blur)
