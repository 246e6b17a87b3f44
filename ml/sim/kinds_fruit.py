"""The fruit-like kinds (and the ficus branch): geometry samplers and solid-texture shaders.

Colours are BGR in [0, 1]. Each sampler returns a :class:`~ml.sim.objects.Shape` in object units
(longest half extent about 1) and a dict of per-instance parameters; each shader turns the
visible surface points into a :class:`~ml.sim.objects.Material`. Poles: the stem sits at +z of
the object frame, the blossom end at -z, so the flipped side shows the other end.
"""

from __future__ import annotations

import math

import numpy as np

from ml.sim.geometry import Part, frame_along, rot_x, rot_y, rot_z
from ml.sim.materials import (
    STEM_BROWN,
    down_direction,
    ground_spot,
    jitter,
    lying,
    polar,
    pores,
    shade_parts,
    stem,
    stem_material,
    upright,
)
from ml.sim.objects import KindDef, Material, Shape, register
from ml.sim.texture import mix, smoothstep

# --- apple -------------------------------------------------------------------------------------


def _apple_sample(rng):
    squash = rng.uniform(0.82, 0.95)
    parts = [Part("ellipsoid", (1.0, rng.uniform(0.94, 1.0), squash))]
    lean = rng.normal(0.0, 0.25, 2)
    parts.append(
        stem((0, 0, squash * 0.72), (lean[0], lean[1], 1.0), 0.045, rng.uniform(0.25, 0.4))
    )
    if rng.random() < 0.2:
        d = np.array([math.cos(a := rng.uniform(0, 2 * math.pi)), math.sin(a), 0.25])
        rot = frame_along(d) @ rot_y(math.pi / 2)
        parts.append(
            Part("ellipsoid", (0.07, 0.16, 0.38), tuple(np.array([0, 0, squash]) + 0.3 * d), rot, 2)
        )
    palettes = [
        ([0.2, 0.65, 0.8], [0.07, 0.07, 0.6]),  # yellow base, red blush (Gala)
        ([0.15, 0.62, 0.45], [0.08, 0.10, 0.45]),  # green, dull red
        ([0.12, 0.09, 0.55], [0.06, 0.04, 0.35]),  # deep red (Red Delicious)
        ([0.25, 0.7, 0.5], [0.2, 0.55, 0.45]),  # green (Granny Smith)
        ([0.2, 0.75, 0.85], [0.1, 0.35, 0.85]),  # golden with orange blush
    ]
    base, blush = palettes[rng.integers(len(palettes))]
    params = {
        "axes": (1.0, 1.0, squash),
        "base": jitter(rng, base),
        "blush": jitter(rng, blush),
        "blush_bias": rng.uniform(-0.4, 0.6),
        "streak": rng.uniform(0.2, 0.8),
    }
    return Shape(parts, upright(rng, 35.0)), params


def _apple_skin(inst, p, loc):
    q = inst.params
    colat, lon = polar(p, q["axes"])
    blush = smoothstep(-0.35, 0.35, inst.noise.fbm(p, 1.3) + q["blush_bias"])
    streak_p = np.stack([np.cos(lon) * 5.0, np.sin(lon) * 5.0, colat * 0.9], axis=1)
    streak = inst.noise(streak_p, 1.6, octave=3) * q["streak"]
    amount = np.clip(blush + 0.35 * streak * blush, 0.0, 1.0)
    albedo = mix(q["base"], q["blush"], amount)
    dots = smoothstep(0.62, 0.78, inst.noise(p, 22.0, octave=4))
    albedo = mix(albedo, q["base"] * 1.25 + 0.08, 0.5 * dots)
    cavity = np.exp(-((colat / 0.32) ** 2))
    albedo = mix(albedo, np.array([0.18, 0.42, 0.45]), 0.6 * np.exp(-((colat / 0.16) ** 2)))
    calyx_r = np.pi - colat
    star = smoothstep(0.05, -0.03, calyx_r - 0.1 * (1.0 + 0.5 * np.cos(5 * lon)))
    star = star * (0.6 + 0.4 * inst.noise(p, 20.0, octave=6))
    albedo = mix(albedo, np.array([0.15, 0.28, 0.3]), 0.7 * star)
    bump = -0.14 * cavity - 0.08 * np.exp(-((calyx_r / 0.25) ** 2)) + 0.01 * star
    return Material(np.clip(albedo, 0, 1), np.full(p.shape[0], 0.5), 38.0, bump)


def _leaf_mat(inst, p, loc):
    m = p.shape[0]
    albedo = mix(
        np.array([0.12, 0.42, 0.18]), np.array([0.2, 0.55, 0.3]), 0.5 + 0.5 * inst.noise(p, 6.0)
    )
    return Material(albedo, np.full(m, 0.35), 30.0, None)


def _apple_shade(inst, hits):
    return shade_parts(inst, hits, {0: _apple_skin, 1: stem_material(STEM_BROWN), 2: _leaf_mat})


# --- tomato ------------------------------------------------------------------------------------


def _tomato_sample(rng):
    squash = rng.uniform(0.68, 0.85)
    parts = [Part("ellipsoid", (1.0, rng.uniform(0.93, 1.0), squash))]
    n = int(rng.integers(5, 8))
    phase = rng.uniform(0, 2 * math.pi)
    for k in range(n):
        a = phase + 2 * math.pi * k / n + rng.normal(0, 0.12)
        length = rng.uniform(0.22, 0.34)
        rot = rot_z(a) @ rot_y(rng.uniform(0.2, 0.45))
        c = np.array([math.cos(a), math.sin(a), 0]) * length * 0.85 + [0, 0, squash * 0.97]
        parts.append(Part("ellipsoid", (length, 0.055, 0.018), tuple(c), rot, 1))
    parts.append(stem((0, 0, squash * 0.95), rng.normal(0, 0.2, 3) + [0, 0, 1], 0.05, 0.16, 1))
    params = {
        "axes": (1.0, 1.0, squash),
        "red": jitter(rng, [0.08, 0.14, 0.82] if rng.random() < 0.8 else [0.06, 0.32, 0.9]),
        "shoulder": rng.uniform(0.0, 0.6),
        "lobes": n,
    }
    return Shape(parts, upright(rng, 25.0)), params


def _tomato_skin(inst, p, loc):
    q = inst.params
    colat, lon = polar(p, q["axes"])
    albedo = q["red"] * (1.0 + 0.08 * inst.noise.fbm(p, 2.0))[:, None]
    shoulder = q["shoulder"] * np.exp(-((colat / 0.6) ** 2))
    albedo = mix(albedo, np.array([0.12, 0.5, 0.55]), shoulder)
    scar = np.exp(-(((np.pi - colat) / 0.06) ** 2))
    albedo = mix(albedo, np.array([0.45, 0.65, 0.75]), 0.7 * scar)
    lobes = np.cos(q["lobes"] * lon) * np.sin(colat) ** 2
    bump = 0.02 * lobes - 0.06 * np.exp(-((colat / 0.25) ** 2))
    return Material(albedo, np.full(p.shape[0], 0.9), 70.0, bump)


def _tomato_calyx(inst, p, loc):
    m = p.shape[0]
    albedo = mix(
        np.array([0.12, 0.4, 0.2]), np.array([0.2, 0.55, 0.35]), 0.5 + 0.5 * inst.noise(p, 9.0)
    )
    return Material(albedo, np.full(m, 0.15), 12.0, None)


def _tomato_shade(inst, hits):
    return shade_parts(inst, hits, {0: _tomato_skin, 1: _tomato_calyx})


# --- orange ------------------------------------------------------------------------------------


def _orange_sample(rng):
    squash = rng.uniform(0.9, 1.0)
    parts = [Part("ellipsoid", (1.0, rng.uniform(0.96, 1.0), squash))]
    parts.append(Part("cylinder", (0.09, 0.025), (0, 0, squash - 0.005), np.eye(3), 1))
    params = {
        "axes": (1.0, 1.0, squash),
        "color": jitter(rng, [0.03, rng.uniform(0.38, 0.55), 0.95], 0.04),
        "pore_freq": rng.uniform(34.0, 44.0),
        "navel": rng.uniform(0.08, 0.2),
    }
    return Shape(parts, upright(rng, 70.0)), params


def _orange_skin(inst, p, loc):
    q = inst.params
    colat, lon = polar(p, q["axes"])
    pit, bump = pores(inst, p, q["pore_freq"], 0.006)
    albedo = q["color"] * (1.0 - 0.12 * pit + 0.06 * inst.noise.fbm(p, 2.5))[:, None]
    navel_r = np.pi - colat
    navel = np.exp(-((navel_r / q["navel"]) ** 2))
    albedo = mix(albedo, q["color"] * 0.7, 0.5 * navel)
    bump = bump - 0.05 * navel + 0.01 * np.sin(navel_r * 60) * navel
    bump = bump - 0.03 * np.exp(-((colat / 0.12) ** 2))
    return Material(np.clip(albedo, 0, 1), np.full(p.shape[0], 0.35), 16.0, bump)


def _orange_shade(inst, hits):
    return shade_parts(inst, hits, {0: _orange_skin, 1: stem_material([0.12, 0.35, 0.35])})


# --- lime, lemon -------------------------------------------------------------------------------


def _citrus_sample(rng, lemon: bool):
    if lemon:
        a = rng.uniform(0.66, 0.76)
        parts = [
            Part("ellipsoid", (a, a * rng.uniform(0.95, 1.0), 0.86)),
            Part("ellipsoid", (0.17, 0.17, 0.2), (0, 0, 0.84)),
            Part("ellipsoid", (0.13, 0.13, 0.12), (0, 0, -0.86)),
        ]
        color = jitter(rng, [0.08, rng.uniform(0.72, 0.85), 0.95], 0.04)
        patch = [0.15, 0.6, 0.5]
    else:
        a = rng.uniform(0.8, 0.92)
        parts = [
            Part("ellipsoid", (a, a * rng.uniform(0.95, 1.0), 1.0)),
            Part("ellipsoid", (0.1, 0.1, 0.08), (0, 0, 0.98)),
        ]
        color = jitter(rng, [0.12, rng.uniform(0.5, 0.62), rng.uniform(0.2, 0.35)], 0.05)
        patch = [0.2, 0.7, 0.65]
    parts.append(Part("cylinder", (0.06, 0.02), (0, 0, -parts[0].size[2] - 0.005), np.eye(3), 1))
    params = {
        "axes": parts[0].size,
        "color": color,
        "patch": jitter(rng, patch),
        "patch_bias": rng.uniform(-0.9, -0.2),
        "pore_freq": rng.uniform(36.0, 46.0),
    }
    rest = lying(rng)
    params["down"] = down_direction(rest)
    return Shape(parts, rest), params


def _citrus_skin(inst, p, loc):
    q = inst.params
    pit, bump = pores(inst, p, q["pore_freq"], 0.005)
    patch = smoothstep(0.0, 0.4, inst.noise.fbm(p, 1.5) + q["patch_bias"])
    albedo = mix(q["color"], q["patch"], patch) * (1.0 - 0.1 * pit)[:, None]
    colat, _ = polar(p, q["axes"])
    albedo = mix(albedo, q["color"] * 0.8, 0.4 * np.exp(-(((np.pi - colat) / 0.2) ** 2)))
    spot = ground_spot(p, q["down"], 0.55) * (0.6 + 0.4 * inst.noise(p, 4.0, 10))
    albedo = mix(albedo, np.array([0.45, 0.8, 0.8]), 0.75 * np.clip(spot, 0, 1))
    return Material(np.clip(albedo, 0, 1), np.full(p.shape[0], 0.45), 26.0, bump)


def _citrus_shade(inst, hits):
    return shade_parts(inst, hits, {0: _citrus_skin, 1: stem_material([0.12, 0.3, 0.3])})


# --- kiwi --------------------------------------------------------------------------------------


def _kiwi_sample(rng):
    parts = [Part("ellipsoid", (rng.uniform(0.72, 0.82), rng.uniform(0.66, 0.74), 1.0))]
    parts.append(Part("ellipsoid", (0.05, 0.05, 0.06), (0, 0, -1.0), np.eye(3), 1))
    rest = lying(rng)
    params = {
        "axes": parts[0].size,
        "color": jitter(rng, [0.2, 0.34, 0.47], 0.08),
        "down": down_direction(rest),
    }
    return Shape(parts, rest), params


def _kiwi_skin(inst, p, loc):
    q = inst.params
    fuzz = inst.noise(p, 60.0, octave=6) + 0.5 * inst.noise(p, 140.0, octave=8)
    tone = 1.0 + 0.12 * inst.noise.fbm(p, 2.0) + 0.16 * fuzz
    albedo = q["color"] * tone[:, None]
    colat, _ = polar(p, q["axes"])
    ring = np.exp(-(((colat - 0.12) / 0.05) ** 2))
    albedo = mix(
        albedo, np.array([0.1, 0.16, 0.22]), 0.8 * ring + 0.5 * np.exp(-((colat / 0.08) ** 2))
    )
    spot = ground_spot(p, q["down"], 0.6)
    albedo = mix(albedo, np.array([0.3, 0.5, 0.62]), 0.6 * spot)  # a pale, rubbed patch
    bump = 0.006 * fuzz * (1.0 - spot) - 0.04 * np.exp(-((colat / 0.15) ** 2))
    return Material(np.clip(albedo, 0, 1), np.full(p.shape[0], 0.03 + 0.1 * spot), 4.0, bump)


def _kiwi_shade(inst, hits):
    return shade_parts(inst, hits, {0: _kiwi_skin, 1: stem_material([0.08, 0.14, 0.2])})


# --- plum --------------------------------------------------------------------------------------


def _plum_sample(rng):
    parts = [Part("ellipsoid", (rng.uniform(0.85, 0.95), rng.uniform(0.8, 0.9), 1.0))]
    if rng.random() < 0.6:
        parts.append(stem((0, 0, 0.9), rng.normal(0, 0.3, 3) + [0, 0, 1], 0.035, 0.25))
    purple = rng.random() < 0.7
    params = {
        "axes": parts[0].size,
        "color": jitter(rng, [0.3, 0.08, 0.28] if purple else [0.12, 0.06, 0.45], 0.1),
        "bloom": rng.uniform(0.1, 0.35),
    }
    rest = lying(rng, 30.0) if rng.random() < 0.6 else upright(rng, 40.0)
    params["down"] = down_direction(rest)
    return Shape(parts, rest), params


def _plum_skin(inst, p, loc):
    q = inst.params
    colat, lon = polar(p, q["axes"])
    bloom = q["bloom"] * (0.5 + 0.5 * inst.noise.fbm(p, 3.0))
    albedo = mix(q["color"], np.array([0.55, 0.45, 0.5]), bloom)
    dist = np.abs(np.angle(np.exp(1j * lon)))
    suture = np.exp(-((dist / 0.07) ** 2)) * np.sin(colat)
    bump = -0.03 * suture - 0.08 * np.exp(-((colat / 0.25) ** 2))
    spot = ground_spot(p, q["down"], 0.6)
    albedo = mix(albedo, q["color"] * 0.5 + np.array([0.05, 0.12, 0.2]), 0.7 * spot)
    albedo = mix(albedo, albedo * 0.7, suture)
    return Material(np.clip(albedo, 0, 1), np.full(p.shape[0], 0.22), 9.0, bump)


def _plum_shade(inst, hits):
    return shade_parts(inst, hits, {0: _plum_skin, 1: stem_material(STEM_BROWN)})


# --- pear --------------------------------------------------------------------------------------


def _pear_sample(rng):
    body = rng.uniform(0.58, 0.66)
    neck = rng.uniform(0.32, 0.4)
    parts = [Part("ellipsoid", (body, body, body), (0, 0, -0.42))]
    for t in np.linspace(0.0, 1.0, 6)[1:]:
        r = body + (neck - body) * t**0.8
        parts.append(Part("ellipsoid", (r, r, 0.3 + 0.2 * t), (0, 0, -0.42 + 0.74 * t)))
    bend = rng.normal(0, 0.3, 2)
    parts.append(stem((0, 0, 0.74), (bend[0], bend[1], 1.0), 0.04, rng.uniform(0.2, 0.32)))
    params = {
        "color": jitter(rng, [0.18, rng.uniform(0.62, 0.78), rng.uniform(0.55, 0.78)], 0.05),
        "blush": rng.uniform(0.0, 0.7),
        "russet": rng.uniform(0.1, 0.6),
    }
    return Shape(parts, lying(rng, 15.0), smooth=0.08), params


def _pear_skin(inst, p, loc):
    q = inst.params
    blush = q["blush"] * smoothstep(-0.2, 0.5, inst.noise.fbm(p, 1.2))
    albedo = mix(q["color"], np.array([0.12, 0.25, 0.6]), blush)
    speck = smoothstep(0.5, 0.7, inst.noise(p, 30.0, octave=4)) * q["russet"]
    albedo = mix(albedo, np.array([0.15, 0.3, 0.45]), speck)
    bottom = np.linalg.norm(p - [0, 0, -1.0], axis=1)
    star = np.exp(-((bottom / 0.1) ** 2))
    albedo = mix(albedo, np.array([0.1, 0.15, 0.2]), 0.8 * star)
    return Material(np.clip(albedo, 0, 1), np.full(p.shape[0], 0.3), 16.0, -0.03 * star)


def _pear_shade(inst, hits):
    return shade_parts(inst, hits, {0: _pear_skin, 1: stem_material(STEM_BROWN)})


# --- banana ------------------------------------------------------------------------------------


def _banana_sample(rng):
    half_angle = rng.uniform(0.45, 0.75)
    radius = 0.95 / math.sin(half_angle)
    thick = rng.uniform(0.16, 0.21)
    n = 20
    parts = []
    seg = 2 * half_angle * radius / n
    for k in range(n):
        u = -1 + (2 * k + 1) / n
        a = u * half_angle
        center = (radius * math.sin(a), radius * (1 - math.cos(a)) - radius * 0.12, 0.0)
        tangent = (math.cos(a), math.sin(a), 0.0)
        r = thick * (1.0 - 0.6 * abs(u) ** 3)
        parts.append(Part("ellipsoid", (r, r * 0.92, seg * 2.2), center, frame_along(tangent), 0))
    end_dir = np.array([math.cos(half_angle), math.sin(half_angle), 0.0])
    end = np.array(parts[-1].center) + end_dir * seg * 1.6
    parts.append(stem(end, end_dir + [0, 0.25, 0.1], 0.045, 0.16))
    tip = (
        np.array(parts[0].center)
        - np.array([math.cos(half_angle), -math.sin(half_angle), 0]) * seg * 2.1
    )
    parts.append(Part("ellipsoid", (0.035, 0.035, 0.045), tuple(tip), np.eye(3), 2))
    params = {
        "color": jitter(rng, [0.08, rng.uniform(0.7, 0.82), rng.uniform(0.85, 0.95)], 0.04),
        "green": rng.uniform(0.0, 0.6),
        "spots": rng.uniform(0.0, 0.7),
        "half_angle": half_angle,
    }
    return Shape(parts, rot_x(rng.uniform(-0.15, 0.15)), smooth=0.03), params


def _banana_skin(inst, p, loc):
    q = inst.params
    along = np.clip(p[:, 0] / 1.0, -1, 1)
    albedo = mix(q["color"], np.array([0.15, 0.6, 0.45]), q["green"] * smoothstep(0.2, 1.0, along))
    spots = q["spots"] * smoothstep(0.45, 0.7, inst.noise(p, 9.0, octave=2))
    albedo = mix(albedo, np.array([0.06, 0.16, 0.28]), spots)
    ends = smoothstep(0.82, 0.98, np.abs(along))
    albedo = mix(albedo, np.array([0.12, 0.35, 0.35]), 0.6 * ends)
    ang = np.arctan2(p[:, 2], p[:, 1] - np.mean(p[:, 1]))
    ridges = np.abs(np.cos(2.5 * ang))
    return Material(np.clip(albedo, 0, 1), np.full(p.shape[0], 0.3), 18.0, 0.012 * ridges)


def _banana_shade(inst, hits):
    shaders = {
        0: _banana_skin,
        1: stem_material([0.12, 0.3, 0.32]),
        2: stem_material([0.05, 0.08, 0.1]),
    }
    return shade_parts(inst, hits, shaders)


# --- ficus (a leafy branch) --------------------------------------------------------------------


def _ficus_sample(rng):
    n = int(rng.integers(5, 9))
    bend = rng.uniform(-0.25, 0.25)
    parts = []
    xs = np.linspace(-0.95, 0.55, 6)
    pts = [np.array([x, bend * (x**2 - 0.3), 0.03]) for x in xs]
    for a, b in zip(pts[:-1], pts[1:], strict=True):
        parts.append(stem(a, b - a, 0.022, float(np.linalg.norm(b - a)), 1))
    for k in range(n):
        t = -0.75 + 1.35 * (k + 0.5) / n
        side = 1 if k % 2 == 0 else -1
        base = np.array([t, bend * (t**2 - 0.3), 0.04])
        ang = side * rng.uniform(0.5, 1.1) + rng.normal(0, 0.1)
        length = rng.uniform(0.26, 0.38)
        width = length * rng.uniform(0.38, 0.5)
        d = np.array([math.cos(ang), math.sin(ang), 0.0])
        rot = rot_z(ang) @ rot_x(rng.normal(0, 0.25)) @ rot_y(rng.normal(0, 0.15))
        center = base + d * length * 1.05 + [0, 0, 0.02 + 0.01 * k]
        parts.append(Part("ellipsoid", (length, width, 0.018), tuple(center), rot, 2))
    tip_len = rng.uniform(0.25, 0.34)
    parts.append(
        Part(
            "ellipsoid",
            (tip_len, tip_len * 0.42, 0.018),
            (0.55 + tip_len, 0.0, 0.05),
            rot_z(rng.normal(0, 0.2)),
            2,
        )
    )
    params = {
        "top": jitter(rng, [0.1, rng.uniform(0.3, 0.42), 0.1], 0.1),
        "under": jitter(rng, [0.3, 0.55, 0.35], 0.06),
        "variegated": rng.random() < 0.25,
    }
    return Shape(parts, np.eye(3)), params


def _ficus_leaf(inst, p, loc):
    q = inst.params
    top = loc[:, 2] >= 0
    lx, ly = loc[:, 0], loc[:, 1]
    midrib = np.exp(-((ly / 0.012) ** 2))
    veins = np.exp(-((np.sin((lx - 2.2 * np.abs(ly)) * 28.0) / 0.25) ** 2)) * (1 - midrib)
    albedo = (
        np.where(top[:, None], q["top"], q["under"]) * (1.0 + 0.1 * inst.noise(p, 6.0))[:, None]
    )
    if q["variegated"]:
        edge = smoothstep(0.1, 0.3, inst.noise.fbm(p, 5.0))
        albedo = mix(albedo, np.array([0.55, 0.8, 0.8]), 0.8 * edge * top)
    vein_col = np.where(top[:, None], q["top"] * 1.6 + 0.05, q["under"] * 1.25)
    albedo = mix(albedo, vein_col, np.clip(midrib + np.where(top, 0.3, 0.7) * veins, 0, 1))
    spec = np.where(top, 0.55, 0.08)
    gloss = np.where(top, 45.0, 8.0)
    bump = -0.004 * veins * np.where(top, 1.0, -1.0)
    return Material(np.clip(albedo, 0, 1), spec, gloss, bump)


def _ficus_shade(inst, hits):
    return shade_parts(inst, hits, {1: stem_material([0.12, 0.3, 0.28]), 2: _ficus_leaf})


KNOWN = (
    KindDef("apple", 1.0, _apple_sample, _apple_shade),
    KindDef("tomato", 0.9, _tomato_sample, _tomato_shade),
    KindDef("lime", 0.72, lambda rng: _citrus_sample(rng, lemon=False), _citrus_shade),
    KindDef("lemon", 0.95, lambda rng: _citrus_sample(rng, lemon=True), _citrus_shade),
    KindDef("kiwi", 0.8, _kiwi_sample, _kiwi_shade),
    KindDef("banana", 1.85, _banana_sample, _banana_shade),
    KindDef("pear", 1.2, _pear_sample, _pear_shade),
    KindDef("orange", 1.05, _orange_sample, _orange_shade),
    KindDef("plum", 0.68, _plum_sample, _plum_shade),
    KindDef("ficus", 1.8, _ficus_sample, _ficus_shade),
)
for _kind in KNOWN:
    register(_kind)
