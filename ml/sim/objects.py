"""Object kinds, per-instance sampling and rendering of one object into a lit RGBA sprite.

A *kind* (``"apple"``, ``"mug"`` ...) is a :class:`KindDef`: a sampler that draws one physical
instance (its solid parts, resting pose and material parameters) and a shader that colours the
instance's surface points. An :class:`ObjectInstance` is one such object; it keeps its geometry
and its solid noise, so every view of it in a capture session shows the same object.

:func:`render_object` raycasts the instance for one camera view and shades it (diffuse + Phong
highlight from the scene's light direction, bump texture, ambient) into a :class:`Sprite`.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field

import cv2
import numpy as np

from ml.sim.geometry import Hits, Part, canvas_bounds, raycast, rot_x, rot_z
from ml.sim.rng import child_seed
from ml.sim.texture import Noise3

SIDES: tuple[str, str] = ("front", "back")


@dataclass
class Material:
    """Surface properties for the M visible pixels of :class:`~ml.sim.geometry.Hits`.

    albedo (M, 3) BGR in [0, 1]; spec (M,) highlight strength; gloss (M,) or a float Phong
    exponent; bump (M,) surface height offset in object units (None: smooth); metallic: share
    of the colour that mirrors the room (bright above, dark at the horizon) instead of diffuse.
    """

    albedo: np.ndarray
    spec: np.ndarray
    gloss: np.ndarray | float
    bump: np.ndarray | None = None
    metallic: np.ndarray | float = 0.0


@dataclass
class Shape:
    """One instance's geometry: parts in the object frame and the resting pose on the table."""

    parts: list[Part]
    rest: np.ndarray = field(default_factory=lambda: np.eye(3))  # object -> table frame
    smooth: float = 0.0  # blur normals over this many object units (blends joined parts)


@dataclass
class ObjectInstance:
    """One physical object: kind name, geometry, material parameters and solid noise."""

    kind: str
    shape: Shape
    params: dict
    noise: Noise3
    extent: float  # half of the longest extent, object units


@dataclass(frozen=True)
class KindDef:
    """A kind: ``sample(rng) -> (Shape, params)``, ``shade(inst, hits) -> Material``.

    ``size`` is the kind's typical longest extent relative to an apple (1.0).
    """

    name: str
    size: float
    sample: Callable[[np.random.Generator], tuple[Shape, dict]]
    shade: Callable[[ObjectInstance, Hits], Material]


@dataclass
class Sprite:
    """A rendered object before placement.

    color: (h, w, 3) float32 premultiplied BGR (lit, before the scene's exposure); alpha: (h, w)
    float32 in [0, 1]; origin: (x, y) pixel of the object's centre in the sprite; height_px:
    the object's height above the table in pixels (sets the length of its cast shadow).
    """

    color: np.ndarray
    alpha: np.ndarray
    origin: tuple[float, float]
    height_px: float


@dataclass(frozen=True)
class View:
    """How the camera sees a resting object.

    azimuth_deg: camera position around the object; elevation_deg: 90 = straight down;
    yaw_deg: the object's own turn on the table; side: "front" or the flipped "back".
    """

    azimuth_deg: float = 0.0
    elevation_deg: float = 90.0
    yaw_deg: float = 0.0
    side: str = "front"


_REGISTRY: dict[str, KindDef] = {}


def register(kind: KindDef) -> KindDef:
    """Add ``kind`` to the registry (used by the kind modules at import)."""
    _REGISTRY[kind.name] = kind
    return kind


def kind_def(name: str) -> KindDef:
    """The :class:`KindDef` called ``name``; ``KeyError`` with the known names otherwise."""
    if name not in _REGISTRY:
        raise KeyError(f"unknown object kind {name!r}; known: {', '.join(sorted(_REGISTRY))}")
    return _REGISTRY[name]


def sample_instance(kind: str, rng: np.random.Generator) -> ObjectInstance:
    """Draw one instance of ``kind`` (size, colour, texture, shape, stem/leaf vary)."""
    spec = kind_def(kind)
    shape, params = spec.sample(rng)
    noise = Noise3(np.random.default_rng(child_seed(rng)))
    centers = np.array([p.center for p in shape.parts], dtype=np.float64)
    radii = np.array([p.radius() for p in shape.parts])[:, None]
    extent = float(np.max((centers + radii).max(axis=0) - (centers - radii).min(axis=0))) / 2
    return ObjectInstance(kind, shape, params, noise, extent)


def object_rotation(inst: ObjectInstance, view: View) -> tuple[np.ndarray, np.ndarray]:
    """(object -> camera, object -> table) rotations for ``view``."""
    if view.side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}, got {view.side!r}")
    flip = rot_x(math.pi) if view.side == "back" else np.eye(3)
    table = rot_z(math.radians(view.yaw_deg - view.azimuth_deg)) @ flip @ inst.shape.rest
    tilt = math.radians(90.0 - float(np.clip(view.elevation_deg, 0.0, 90.0)))
    return rot_x(tilt) @ table, table


def _height(parts: list[Part], table: np.ndarray) -> float:
    tops = [(table @ np.asarray(p.center))[2] + p.z_extent(table) for p in parts]
    bottoms = [(table @ np.asarray(p.center))[2] - p.z_extent(table) for p in parts]
    return float(max(tops) - min(bottoms))


def _smooth_normals(normal: np.ndarray, mask: np.ndarray, sigma: float) -> np.ndarray:
    """Blur (h, w, 3) normals inside ``mask`` (normalised convolution), renormalise."""
    m = mask.astype(np.float32)
    n = cv2.GaussianBlur((normal * m[..., None]).astype(np.float32), (0, 0), sigma)
    n /= np.maximum(cv2.GaussianBlur(m, (0, 0), sigma), 1e-4)[..., None]
    n = np.where(mask[..., None], n, normal)
    return n / np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-6)


def _bump_normals(normal: np.ndarray, bump: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """Tilt (h, w, 3) normals by the gradient of the (h, w) pixel-unit height map ``bump``."""
    gy, gx = np.gradient(bump)
    inner = cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    gx = np.where(inner, gx, 0.0)
    gy = np.where(inner, gy, 0.0)
    n = normal - np.stack([gx, gy, np.zeros_like(gx)], axis=2) * normal[..., 2:3]
    return n / np.maximum(np.linalg.norm(n, axis=2, keepdims=True), 1e-6)


def environment(reflect: np.ndarray, light: np.ndarray, up: np.ndarray) -> np.ndarray:
    """(M,) brightness of the room seen along unit reflection vectors: straight up the robot
    and camera (darkish), a bright ceiling band around them, dim walls at the horizon, and the
    lamp. ``up``: the table normal in the same frame."""
    height = np.clip(reflect @ up, -1.0, 1.0)
    ceiling = 0.85 * np.exp(-(((height - 0.5) / 0.25) ** 2))
    walls = 0.25 + 0.1 * np.cos(3.0 * np.arctan2(reflect[:, 1], reflect[:, 0]))
    robot = -0.1 * np.clip((height - 0.85) / 0.15, 0.0, 1.0)
    toward = np.clip(reflect @ light, 0.0, 1.0) ** 6
    return walls * (height > -0.2) + ceiling + robot + 0.5 * toward


def shade(
    mat: Material,
    normal: np.ndarray,
    light: np.ndarray,
    ambient: float,
    up: np.ndarray | None = None,
) -> np.ndarray:
    """Lit colour (M, 3) of ``mat`` with (M, 3) ``normal`` s: ambient (more on up-facing
    normals) + Lambert + Blinn-Phong highlight, metals mirror :func:`environment`.

    ``light`` is the unit direction towards the lamp in the same frame as ``normal``; the
    camera looks along -z; ``up`` is the table normal (default +z). The paper (normal +z)
    receives ``ambient + (1-ambient)*light_z``.
    """
    view = np.array([0.0, 0.0, 1.0])
    up = view if up is None else up
    half = light + view
    half = half / np.linalg.norm(half)
    diffuse = np.clip(normal @ light, 0.0, 1.0)
    sky = ambient * (0.55 + 0.45 * np.clip(normal @ up, 0.0, 1.0))
    gloss = mat.gloss if np.isscalar(mat.gloss) else np.asarray(mat.gloss)
    highlight = mat.spec * np.clip(normal @ half, 0.0, 1.0) ** gloss
    matte = (sky + (1.0 - ambient) * diffuse)[:, None]
    metallic = np.broadcast_to(np.asarray(mat.metallic, dtype=np.float64), highlight.shape)
    if np.any(metallic > 0):
        reflect = 2.0 * normal[:, 2:3] * normal - view
        paper = ambient + (1.0 - ambient) * light[2]
        mirror = (environment(reflect, light, up) * paper)[:, None]
        matte = matte * (1.0 - metallic[:, None]) + mirror * metallic[:, None]
    return mat.albedo * matte + highlight[:, None]


def render_object(
    inst: ObjectInstance,
    view: View,
    size_px: float,
    light: np.ndarray,
    ambient: float,
) -> Sprite:
    """Render ``inst`` seen from ``view`` at ``size_px`` pixels (its longest extent).

    ``light``: unit 3-vector towards the lamp in the camera frame (x right, y down, z towards
    the camera); ``ambient``: share of light that is not directional. Returns a :class:`Sprite`.
    """
    rot, table = object_rotation(inst, view)
    scale = size_px / (2.0 * inst.extent)
    x0, y0, x1, y1 = canvas_bounds(inst.shape.parts, rot, scale, margin=3.0)
    w, h = int(math.ceil(x1 - x0)), int(math.ceil(y1 - y0))
    origin = (-x0, -y0)
    hits = raycast(inst.shape.parts, rot, scale, (h, w), origin)
    mask = np.zeros((h, w), dtype=bool)
    mask[hits.index] = True
    normal = np.zeros((h, w, 3))
    normal[..., 2] = 1.0
    normal[hits.index] = hits.normal
    if inst.shape.smooth > 0:
        normal = _smooth_normals(normal, mask, inst.shape.smooth * scale)
    mat = kind_def(inst.kind).shade(inst, hits)
    if mat.bump is not None:
        bump = np.zeros((h, w))
        bump[hits.index] = mat.bump * scale
        normal = _bump_normals(normal, bump, mask)
    up = (rot @ table.T)[:, 2]  # the table normal in the camera frame
    lit = shade(mat, normal[hits.index], light, ambient, up)
    color = np.zeros((h, w, 3), dtype=np.float32)
    color[hits.index] = lit
    return _antialias(color, mask, origin, _height(inst.shape.parts, table) * scale)


def _antialias(color: np.ndarray, mask: np.ndarray, origin, height_px: float) -> Sprite:
    """Soften the binary silhouette (alpha 0.5 stays on the silhouette) and premultiply."""
    m = mask.astype(np.float32)
    alpha = cv2.GaussianBlur(m, (5, 5), 0.6)
    spread = cv2.GaussianBlur(color * m[..., None], (5, 5), 1.0)
    weight = cv2.GaussianBlur(m, (5, 5), 1.0)[..., None]
    outside = spread / np.maximum(weight, 1e-4)
    color = np.where(mask[..., None], color, outside) * alpha[..., None]
    return Sprite(color.astype(np.float32), alpha, origin, float(height_px))
