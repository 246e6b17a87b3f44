"""Helpers shared by the kind modules: colour jitter, resting poses, stems, per-part shading."""

from __future__ import annotations

import math

import numpy as np

from ml.sim.geometry import Hits, Part, frame_along, rot_x, rot_z
from ml.sim.objects import Material, ObjectInstance
from ml.sim.texture import smoothstep

STEM_BROWN = np.array([0.10, 0.22, 0.32])


def jitter(rng: np.random.Generator, color, amount: float = 0.06) -> np.ndarray:
    """``color`` (BGR) with a little per-channel variation, clipped to [0, 1]."""
    return np.clip(np.asarray(color) * (1.0 + rng.normal(0.0, amount, 3)), 0.0, 1.0)


def upright(rng: np.random.Generator, max_tilt_deg: float) -> np.ndarray:
    """A resting pose: stem up, tilted by up to ``max_tilt_deg``, spun about its own axis."""
    tilt = math.radians(rng.uniform(0.0, max_tilt_deg))
    return rot_z(rng.uniform(0, 2 * math.pi)) @ rot_x(tilt) @ rot_z(rng.uniform(0, 2 * math.pi))


def lying(rng: np.random.Generator, max_tilt_deg: float = 10.0) -> np.ndarray:
    """A resting pose for a fruit lying on its side (pole axis in the table plane)."""
    tilt = math.radians(rng.uniform(-max_tilt_deg, max_tilt_deg))
    return rot_x(math.pi / 2 + tilt) @ rot_z(rng.uniform(0, 2 * math.pi))


def down_direction(rest: np.ndarray) -> np.ndarray:
    """The object-frame direction that faces the table when the object rests in ``rest``
    (front side up); the flipped side shows it to the camera."""
    return rest.T @ np.array([0.0, 0.0, -1.0])


def ground_spot(p: np.ndarray, down: np.ndarray, width: float) -> np.ndarray:
    """(M,) weight in [0, 1] of the pale spot where a fruit lay on the ground, around the
    object-frame direction ``down`` (``width`` in radians)."""
    d = p / np.maximum(np.linalg.norm(p, axis=1, keepdims=True), 1e-9)
    angle = np.arccos(np.clip(d @ down, -1.0, 1.0))
    return np.exp(-((angle / width) ** 2))


def polar(p: np.ndarray, axes=(1.0, 1.0, 1.0)) -> tuple[np.ndarray, np.ndarray]:
    """(colatitude from +z in [0, pi], longitude) of object points on a body with ``axes``."""
    q = p / np.asarray(axes)
    r = np.maximum(np.linalg.norm(q, axis=1), 1e-9)
    return np.arccos(np.clip(q[:, 2] / r, -1.0, 1.0)), np.arctan2(q[:, 1], q[:, 0])


def stem(base, direction, radius, length, tag=1) -> Part:
    """A cylinder of ``radius`` from ``base`` along ``direction`` (object frame)."""
    d = np.asarray(direction, dtype=np.float64)
    d = d / np.linalg.norm(d)
    center = np.asarray(base) + d * length / 2
    return Part("cylinder", (radius, length / 2), tuple(center), frame_along(d), tag)


def pores(inst: ObjectInstance, p: np.ndarray, freq: float, depth: float):
    """(darkening in [0, 1], bump) of skin pores / dimples at ``freq`` per unit."""
    n = inst.noise(p, freq, octave=5) + 0.5 * inst.noise(p, freq * 2.1, octave=9)
    pit = smoothstep(0.2, 0.9, n)
    return pit, -depth * pit


def plain(albedo: np.ndarray, m: int, spec: float, gloss: float) -> Material:
    """A uniform material for ``m`` pixels."""
    return Material(np.broadcast_to(albedo, (m, 3)).copy(), np.full(m, spec), gloss, np.zeros(m))


def combine(hits: Hits, by_tag: dict[int, Material]) -> Material:
    """Assemble per-tag materials (each computed for its own pixels) into one."""
    m = hits.count
    out = Material(np.zeros((m, 3)), np.zeros(m), np.ones(m), np.zeros(m), np.zeros(m))
    for tag, mat in by_tag.items():
        sel = hits.tag == tag
        out.albedo[sel] = mat.albedo
        out.spec[sel] = mat.spec
        out.gloss[sel] = mat.gloss
        out.bump[sel] = 0.0 if mat.bump is None else mat.bump
        out.metallic[sel] = mat.metallic
    return out


def shade_parts(inst: ObjectInstance, hits: Hits, shaders: dict) -> Material:
    """Call ``shaders[tag](inst, obj_points, local_points)`` for each tag's pixels; combine."""
    mats = {}
    for tag, shader in shaders.items():
        sel = hits.tag == tag
        if sel.any():
            mats[tag] = shader(inst, hits.obj[sel], hits.local[sel])
    return combine(hits, mats)


def stem_material(color):
    def shader(inst, p, loc):
        m = p.shape[0]
        tone = 1.0 + 0.25 * inst.noise(p, 12.0, octave=7)
        return Material(np.asarray(color) * tone[:, None], np.full(m, 0.08), 8.0, None)

    return shader


def solid(color, spec: float, gloss: float, grain: float = 0.04, freq: float = 8.0):
    """A shader for a uniform material with a little solid-noise grain (``color`` BGR or a
    params key)."""

    def shader(inst, p, loc):
        base = np.asarray(inst.params[color] if isinstance(color, str) else color)
        tone = 1.0 + grain * inst.noise(p, freq, octave=11)
        m = p.shape[0]
        return Material(np.clip(base * tone[:, None], 0, 1), np.full(m, spec), gloss, None)

    return shader


def text_mask(inst, u: np.ndarray, v: np.ndarray, lines: int, salt: float = 0.0) -> np.ndarray:
    """Pseudo printed text in the unit rectangle (u, v in [0, 1]): (M,) coverage in [0, 1]."""
    row = np.floor(v * lines)
    in_row = np.abs((v * lines) % 1.0 - 0.5) < 0.28
    word = inst.noise(np.stack([u * 6.0, row * 3.7 + salt, np.full_like(u, salt)], axis=1), 1.0, 12)
    glyph = np.sin(u * 90.0 + row * 1.3) > -0.2
    inside = (u > 0) & (u < 1) & (v > 0) & (v < 1)
    return (inside & in_row & glyph & (word > -0.15)).astype(np.float64)


def cyl_coords(loc: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(angle about z, radius, z) of part-frame points."""
    return np.arctan2(loc[:, 1], loc[:, 0]), np.hypot(loc[:, 0], loc[:, 1]), loc[:, 2]


def chain(points: np.ndarray, radius, tag: int = 0, overlap: float = 2.5) -> list[Part]:
    """A smooth tube through ``points`` (N, 3): one ellipsoid per segment, each reaching
    ``overlap`` segment lengths along the curve (shortened at the ends) so the bumps blend."""
    parts = []
    radii = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(points),))
    seg = np.linalg.norm(np.diff(points, axis=0), axis=1)
    run = np.concatenate([[0.0], np.cumsum(seg)])
    for k in range(len(points) - 1):
        a, b = points[k], points[k + 1]
        if seg[k] < 1e-9:
            continue
        r = float((radii[k] + radii[k + 1]) / 2)
        mid = (run[k] + run[k + 1]) / 2
        to_end = min(mid, run[-1] - mid) + 0.6 * r
        half = max(min(overlap * seg[k], to_end), r)
        parts.append(Part("ellipsoid", (r, r, half), tuple((a + b) / 2), frame_along(b - a), tag))
    return parts
