"""The cell's lamp and its white paper work area.

One :class:`Lighting` per scene (or per capture session): the lamp's direction and elevation,
ambient share, colour, the brightness gradient it draws across the paper, lens vignetting, a
glossy sheen of the lamp on the paper, and the paper's own tint. Image frame: x to the right,
y down; the lamp's ``azimuth`` is the image direction from the scene towards the lamp.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np

from ml.config import SimParams
from ml.sim.texture import value_noise_2d


@dataclass(frozen=True)
class Lighting:
    """A lamp above the work area (angles in radians, colours BGR)."""

    azimuth: float  # image direction towards the lamp
    elevation: float  # above the table plane
    ambient: float  # share of light that is not from the lamp
    gradient: float  # relative drop of paper brightness from the lit to the far side
    vignetting: float  # relative darkening in the image corners
    color: tuple[float, float, float]  # lamp colour (gain per channel)
    paper: tuple[float, float, float]  # paper albedo
    sheen: tuple[float, float, float, float]  # (amplitude, x, y, sigma); x, y, sigma in [0, 1]
    target: float  # exposure: brightest lit paper maps to this (1.0 = white)
    penumbra: float = 0.04  # shadow blur (sigma) growth per pixel of distance from the object
    softness: float = 1.0  # scales the scene's base shadow blur (small: a spot lamp)

    def direction(self, roll_deg: float = 0.0) -> np.ndarray:
        """Unit vector towards the lamp (x right, y down, z up) in a frame rolled by ``roll_deg``.

        A sprite that is later rotated by ``roll_deg`` (``cv2.getRotationMatrix2D`` convention)
        must be shaded with ``direction(roll_deg)``.
        """
        a = self.azimuth + math.radians(roll_deg)
        c = math.cos(self.elevation)
        return np.array([math.cos(a) * c, math.sin(a) * c, math.sin(self.elevation)])

    def paper_shading(self) -> float:
        """Irradiance factor of the flat paper: ambient + direct * sin(elevation)."""
        return self.ambient + (1.0 - self.ambient) * math.sin(self.elevation)

    def shadow_vector(self, height_px: float) -> np.ndarray:
        """Image offset (dx, dy) of the tip of the shadow of something ``height_px`` tall."""
        length = height_px / math.tan(self.elevation)
        return -length * np.array([math.cos(self.azimuth), math.sin(self.azimuth)])


def sample_lighting(rng: np.random.Generator, sim: SimParams) -> Lighting:
    """Draw a lamp set-up; strengths vary between 60 % and 100 % of the ``sim`` values."""
    warm = rng.uniform(-0.02, 0.03)
    tint = rng.normal(0.0, 0.008, 3)
    return Lighting(
        azimuth=rng.uniform(0.0, 2.0 * math.pi),
        elevation=math.radians(
            rng.uniform(sim.light_elevation_min_deg, sim.light_elevation_max_deg)
        ),
        ambient=rng.uniform(0.3, 0.5),
        gradient=sim.light_gradient * rng.uniform(0.6, 1.0),
        vignetting=sim.vignetting * rng.uniform(0.6, 1.0),
        color=(1.0 - warm, 1.0, 1.0 + warm * 0.6),
        paper=tuple(float(v) for v in np.clip(np.array([0.94, 0.95, 0.95]) + tint, 0, 1)),
        sheen=(
            sim.paper_sheen * rng.uniform(0.3, 1.0),
            rng.uniform(0.25, 0.75),
            rng.uniform(0.25, 0.75),
            rng.uniform(0.12, 0.3),
        ),
        target=rng.uniform(0.9, 0.98),
        penumbra=sim.shadow_penumbra * rng.uniform(0.25, 1.5),  # spot lamp .. diffuse lamp
        softness=rng.uniform(0.3, 1.2),
    )


def _grid(height: int, width: int, step: int = 4) -> tuple[np.ndarray, np.ndarray, tuple[int, int]]:
    """Pixel coordinates (ys, xs) of a grid every ``step`` pixels (smooth fields are computed
    on it and resized), and the grid's (rows, cols)."""
    rows, cols = height // step + 2, width // step + 2
    ys = (np.arange(rows, dtype=np.float32) * (height - 1) / (rows - 1))[:, None]
    xs = (np.arange(cols, dtype=np.float32) * (width - 1) / (cols - 1))[None, :]
    return ys, xs, (rows, cols)


def _upsample(field: np.ndarray, height: int, width: int) -> np.ndarray:
    return cv2.resize(field.astype(np.float32), (width, height), interpolation=cv2.INTER_LINEAR)


def illumination(light: Lighting, height: int, width: int) -> np.ndarray:
    """(H, W) float32 lamp falloff x vignetting, in (0, 1]: multiplies every lit surface."""
    ys, xs, _ = _grid(height, width)
    diag = math.hypot(width, height)
    lamp_x = width / 2 + math.cos(light.azimuth) * 0.75 * diag
    lamp_y = height / 2 + math.sin(light.azimuth) * 0.75 * diag
    d2 = ((xs - lamp_x) ** 2 + (ys - lamp_y) ** 2) / diag**2
    f = 1.0 / (1.0 + 2.0 * d2)
    f = (f - f.min()) / max(float(f.max() - f.min()), 1e-6)
    falloff = 1.0 - light.gradient * (1.0 - f)
    r2 = ((xs - width / 2) ** 2 + (ys - height / 2) ** 2) / ((width / 2) ** 2 + (height / 2) ** 2)
    field = falloff * (1.0 - light.vignetting * r2)
    return _upsample(field / field.max(), height, width)


def sheen(light: Lighting, height: int, width: int) -> np.ndarray:
    """(H, W) float32 additive glossy reflection of the lamp on the paper."""
    amp, cx, cy, sigma = light.sheen
    ys, xs, _ = _grid(height, width)
    s = sigma * math.hypot(width, height)
    d2 = (xs - cx * width) ** 2 + (ys - cy * height) ** 2
    return _upsample(amp * np.exp(-d2 / (2 * s * s)), height, width)


def paper_texture(rng: np.random.Generator, height: int, width: int, amount: float) -> np.ndarray:
    """(H, W) float32 multiplicative paper structure around 1: grain, fibres and cockling."""
    grain = rng.random((height, width), dtype=np.float32) * np.float32(3.4) - np.float32(1.7)
    n = int(height * width / 900)
    start = rng.random((n, 2)) * [width, height]
    ang = rng.uniform(0, math.pi, n)
    length = rng.uniform(3, 12, n)
    end = start + np.stack([np.cos(ang), np.sin(ang)], axis=1) * length[:, None]
    lines = np.stack([start, end], axis=1).round().astype(np.int32)
    dark = rng.random(n) < 0.5
    fibres = np.zeros((height, width), dtype=np.float32)
    cv2.polylines(fibres, list(lines[dark]), False, -1.0, 1, cv2.LINE_AA)
    cv2.polylines(fibres, list(lines[~dark]), False, 1.0, 1, cv2.LINE_AA)
    structure = cv2.GaussianBlur(0.5 * grain + 0.6 * fibres, (0, 0), 0.7)
    cockle = value_noise_2d(rng, (height, width), (4, 5))
    return np.float32(1.0) + np.float32(amount) * (structure + np.float32(0.8) * cockle)


def paper_radiance(
    light: Lighting, texture: np.ndarray, illum: np.ndarray, glow: np.ndarray | None = None
) -> np.ndarray:
    """(H, W, 3) float32 lit paper, exposure applied: ``texture`` (H, W) x ``illum`` (H, W,
    the lamp field, shadows included) x paper colour, plus the additive (H, W) ``glow``."""
    gain = np.float32(exposure_gain(light) * light.paper_shading())
    field = texture * illum
    field *= gain
    color = np.asarray(light.color, dtype=np.float32)
    out = field[..., None] * (np.asarray(light.paper, dtype=np.float32) * color)
    if glow is not None:
        out += glow[..., None] * color
    return out


def exposure_gain(light: Lighting) -> float:
    """Factor that maps the brightest lit paper to ``light.target``."""
    return light.target / (max(light.paper) * light.paper_shading())
