"""The "unknown" kinds: workshop and household objects that are not fruit.

They are trained as background for open-set work (the paper's 20 unknown objects). Same
conventions as :mod:`ml.sim.kinds_fruit`: object units (longest half extent about 1), BGR
colours, +z of the object frame is up on the front side; the flipped side shows the other face.
"""

from __future__ import annotations

import math

import numpy as np

from ml.sim.geometry import Part, frame_along, rot_x, rot_y, rot_z
from ml.sim.materials import (
    chain,
    cyl_coords,
    jitter,
    shade_parts,
    solid,
    text_mask,
)
from ml.sim.objects import KindDef, Material, Shape, register
from ml.sim.texture import mix, smoothstep

ALONG_X = frame_along((1.0, 0.0, 0.0))
PLASTICS = [
    [0.15, 0.15, 0.75],
    [0.7, 0.35, 0.1],
    [0.15, 0.65, 0.85],
    [0.2, 0.55, 0.2],
    [0.12, 0.12, 0.12],
    [0.85, 0.85, 0.85],
    [0.55, 0.25, 0.55],
    [0.1, 0.4, 0.9],
]
METALS = {
    "steel": [0.6, 0.6, 0.58],
    "zinc": [0.66, 0.66, 0.62],
    "black": [0.2, 0.2, 0.21],
    "brass": [0.3, 0.58, 0.72],
    "copper": [0.25, 0.42, 0.7],
}


def pick(rng: np.random.Generator, options) -> np.ndarray:
    """A jittered random entry of ``options`` (a list of BGR colours)."""
    return jitter(rng, options[int(rng.integers(len(options)))], 0.08)


def metal(rng: np.random.Generator, names=("steel", "zinc")) -> np.ndarray:
    """A metal colour from ``names``, varied in brightness more than in hue."""
    base = np.asarray(METALS[names[int(rng.integers(len(names)))]])
    return np.clip(base * rng.uniform(0.9, 1.1) * (1.0 + rng.normal(0.0, 0.012, 3)), 0.0, 1.0)


def metal_shader(key: str, spec: float = 0.85, gloss: float = 45.0, metallic: float = 0.75):
    """Brushed metal: streaky grain along the part's z axis, mirrored room, strong highlight."""

    def shader(inst, p, loc):
        streak = inst.noise(np.stack([loc[:, 0] * 30, loc[:, 1] * 30, loc[:, 2] * 2], 1), 1.0, 13)
        albedo = np.asarray(inst.params[key]) * (1.0 + 0.06 * streak)[:, None]
        m = p.shape[0]
        return Material(np.clip(albedo, 0, 1), np.full(m, spec), gloss, None, metallic)

    return shader


def lying_roll(rng: np.random.Generator) -> np.ndarray:
    """Rest pose of something long lying along x: a random roll about its axis."""
    return rot_x(rng.uniform(0, 2 * math.pi))


def spin(rng: np.random.Generator) -> np.ndarray:
    """Rest pose of something flat: a random turn about the table normal."""
    return rot_z(rng.uniform(0, 2 * math.pi))


# --- mug ---------------------------------------------------------------------------------------


def _mug_sample(rng):
    r, half = rng.uniform(0.5, 0.6), rng.uniform(0.55, 0.7)
    dx = -0.16
    parts = [Part("cylinder", (r, half, r - 0.06, -half + 0.1), (dx, 0, 0), np.eye(3), 0)]
    arc = 0.62 * half
    ts = np.linspace(-math.pi / 2 + 0.25, math.pi / 2 - 0.25, 10)
    pts = np.stack(
        [dx + r - 0.04 + arc * 0.75 * np.cos(ts), np.zeros_like(ts), arc * np.sin(ts)], 1
    )
    parts += chain(pts, 0.055, tag=1)
    glaze = pick(
        rng,
        [
            [0.92, 0.93, 0.93],
            [0.78, 0.88, 0.92],
            [0.2, 0.15, 0.7],
            [0.6, 0.3, 0.1],
            [0.1, 0.1, 0.1],
            [0.2, 0.7, 0.85],
            [0.3, 0.55, 0.25],
        ],
    )
    params = {
        "glaze": glaze,
        "inside": glaze * rng.uniform(0.85, 1.0),
        "print": pick(rng, PLASTICS),
        "label_at": rng.uniform(-math.pi, math.pi),
        "r": r,
        "half": half,
    }
    return Shape(parts, spin(rng)), params


def _mug_body(inst, p, loc):
    q = inst.params
    ang, rho, z = cyl_coords(loc)
    inside = (rho < q["r"] - 0.03) & (z > -q["half"] + 0.05)  # not the closed bottom
    depth = np.clip((q["half"] - z) / (2 * q["half"]), 0.0, 1.0)  # 0 at the rim
    shade_in = (1.0 - 0.55 * depth**0.7)[:, None]
    albedo = np.where(inside[:, None], q["inside"] * shade_in, q["glaze"]).astype(np.float64)
    rel = np.angle(np.exp(1j * (ang - q["label_at"])))
    u, v = (rel + 0.7) / 1.4, (z + 0.45 * q["half"]) / (0.9 * q["half"])
    logo = text_mask(inst, u, v, 3) * ~inside
    albedo = mix(albedo, q["print"], logo)
    foot = (z < -q["half"] + 0.01) & (rho > q["r"] - 0.1) & (rho < q["r"] - 0.03)
    albedo = mix(albedo, np.array([0.62, 0.72, 0.78]), foot.astype(float))
    spec = np.where(foot, 0.05, 0.6)
    return Material(np.clip(albedo, 0, 1), spec, 70.0, None)


def _mug_shade(inst, hits):
    return shade_parts(inst, hits, {0: _mug_body, 1: solid("glaze", 0.6, 70.0, 0.02)})


# --- screwdriver, pen, marker, battery ----------------------------------------------------------


def _screwdriver_sample(rng):
    rh = rng.uniform(0.12, 0.16)
    parts = [
        Part("cylinder", (rh, 0.36), (-0.5, 0, 0), ALONG_X, 0),
        Part("ellipsoid", (rh, rh, 0.09), (-0.86, 0, 0), ALONG_X, 0),
        Part("cylinder", (rh * 0.55, 0.05), (-0.1, 0, 0), ALONG_X, 1),
        Part("cylinder", (0.028, 0.42), (0.37, 0, 0), ALONG_X, 1),
    ]
    if rng.random() < 0.5:
        parts.append(Part("box", (0.06, 0.034, 0.01), (0.82, 0, 0), np.eye(3), 1))
    else:
        parts.append(Part("prism", (4, 0.02, 0.06, 0.0), (0.82, 0, 0), ALONG_X @ rot_z(0.78), 1))
    params = {"handle": pick(rng, PLASTICS), "grip": pick(rng, PLASTICS), "steel": metal(rng)}
    return Shape(parts, lying_roll(rng)), params


def _screwdriver_handle(inst, p, loc):
    q = inst.params
    ang, _, z = cyl_coords(loc)
    stripe = (np.abs(np.angle(np.exp(1j * ang))) < 0.9).astype(float) * (np.abs(z) < 0.3)
    albedo = mix(q["handle"], q["grip"], stripe)
    flutes = np.cos(8 * ang) * (np.abs(z) < 0.3)
    spec = np.where(stripe > 0, 0.1, 0.5)
    return Material(albedo, spec, 30.0, 0.012 * flutes)


def _screwdriver_shade(inst, hits):
    return shade_parts(inst, hits, {0: _screwdriver_handle, 1: metal_shader("steel")})


def _pen_sample(rng):
    parts = [
        Part("cylinder", (0.065, 0.6), (0.05, 0, 0), ALONG_X, 0),
        Part("ellipsoid", (0.062, 0.062, 0.17), (0.72, 0, 0), ALONG_X, 1),
        Part("cylinder", (0.076, 0.26), (-0.7, 0, 0), ALONG_X, 2),
        Part("box", (0.22, 0.016, 0.012), (-0.7, 0, 0.085), np.eye(3), 2),
    ]
    ink = pick(rng, [[0.6, 0.2, 0.05], [0.1, 0.1, 0.7], [0.1, 0.1, 0.1], [0.2, 0.5, 0.1]])
    params = {"barrel": pick(rng, PLASTICS + [[0.9, 0.9, 0.9]]), "ink": ink, "tip": metal(rng)}
    return Shape(parts, rot_x(rng.uniform(-0.3, 0.3))), params


def _pen_shade(inst, hits):
    shaders = {0: solid("barrel", 0.55, 50.0), 1: metal_shader("tip"), 2: solid("ink", 0.55, 50.0)}
    return shade_parts(inst, hits, shaders)


def _marker_sample(rng):
    parts = [
        Part("cylinder", (0.13, 0.56), (-0.1, 0, 0), ALONG_X, 0),
        Part("cylinder", (0.145, 0.3), (0.72, 0, 0), ALONG_X, 1),
        Part("cylinder", (0.1, 0.03), (-0.68, 0, 0), ALONG_X, 1),
    ]
    rest = lying_roll(rng)
    up = rest.T @ np.array([0.0, 0.0, 1.0])  # the label faces up on the front side
    params = {
        "barrel": jitter(rng, [0.88, 0.88, 0.88] if rng.random() < 0.6 else [0.2, 0.2, 0.2], 0.04),
        "cap": pick(rng, PLASTICS),
        "label_at": math.atan2(up[2], up[1]),
    }
    return Shape(parts, rest), params


def _marker_barrel(inst, p, loc):
    q = inst.params
    z = loc[:, 2]
    rel = np.angle(np.exp(1j * (np.arctan2(p[:, 2], p[:, 1]) - q["label_at"])))
    text = text_mask(inst, (z + 0.45) / 0.8, (rel + 0.7) / 1.4, 2)
    band = (np.abs(z - 0.42) < 0.05).astype(float)
    albedo = mix(mix(q["barrel"], q["cap"], band), np.array([0.1, 0.1, 0.1]), text)
    return Material(albedo, np.full(p.shape[0], 0.4), 30.0, None)


def _marker_shade(inst, hits):
    return shade_parts(inst, hits, {0: _marker_barrel, 1: solid("cap", 0.5, 40.0)})


def _battery_sample(rng):
    r = rng.uniform(0.22, 0.28)
    parts = [
        Part("cylinder", (r, 0.86), (0, 0, 0), ALONG_X, 0),
        Part("cylinder", (0.085, 0.04), (0.9, 0, 0), ALONG_X, 1),
    ]
    schemes = [
        ([0.1, 0.1, 0.1], [0.2, 0.45, 0.75]),
        ([0.1, 0.1, 0.7], [0.15, 0.6, 0.8]),
        ([0.2, 0.5, 0.15], [0.1, 0.1, 0.1]),
        ([0.8, 0.4, 0.1], [0.85, 0.85, 0.85]),
    ]
    a, b = schemes[int(rng.integers(len(schemes)))]
    rest = lying_roll(rng)
    up = rest.T @ np.array([0.0, 0.0, 1.0])  # the label faces up on the front side
    params = {
        "a": jitter(rng, a),
        "b": jitter(rng, b),
        "steel": metal(rng),
        "r": r,
        "band": rng.uniform(0.1, 0.5),
        "label_at": math.atan2(up[2], up[1]),
    }
    return Shape(parts, rest), params


def _battery_wrap(inst, p, loc):
    q = inst.params
    _, rho, z = cyl_coords(loc)
    albedo = mix(q["a"], q["b"], (z > q["band"]).astype(float))
    rel = np.angle(np.exp(1j * (np.arctan2(p[:, 2], p[:, 1]) - q["label_at"])))
    text = text_mask(inst, (z + 0.7) / 1.1, (rel + 0.6) / 1.2, 2)
    albedo = mix(albedo, np.array([0.95, 0.95, 0.95]), text)
    cap = (np.abs(z) > 0.855) | (rho < q["r"] * 0.98)
    albedo = np.where(cap[:, None], q["steel"], albedo)
    return Material(albedo, np.where(cap, 0.8, 0.5), 40.0, None, np.where(cap, 0.7, 0.0))


def _battery_shade(inst, hits):
    return shade_parts(inst, hits, {0: _battery_wrap, 1: metal_shader("steel")})


# --- bolt, nut, washer, gear -------------------------------------------------------------------


def _bolt_sample(rng):
    length = rng.uniform(0.55, 0.72)
    r = rng.uniform(0.1, 0.15)
    head = r * 1.8
    parts = [
        Part("prism", (6, head, 0.1, 0.0), (-length - 0.1, 0, 0), ALONG_X, 0),
        Part("cylinder", (r, length), (0, 0, 0), ALONG_X, 1),
    ]
    params = {
        "metal": metal(rng, ("steel", "zinc", "black", "brass")),
        "pitch": rng.uniform(60, 90),
        "thread_from": rng.uniform(-0.4, 0.1) * length,
    }
    return Shape(parts, lying_roll(rng)), params


def _bolt_shaft(inst, p, loc):
    q = inst.params
    z = loc[:, 2]
    thread = np.sin(z * q["pitch"]) * (z > q["thread_from"])
    albedo = np.asarray(q["metal"]) * (1.0 - 0.15 * (thread < -0.6))[:, None]
    return Material(albedo, np.full(p.shape[0], 0.8), 35.0, 0.01 * thread, 0.75)


def _bolt_shade(inst, hits):
    return shade_parts(inst, hits, {0: metal_shader("metal"), 1: _bolt_shaft})


def _nut_sample(rng):
    half = rng.uniform(0.3, 0.45)
    parts = [Part("prism", (6, 0.86, half, rng.uniform(0.42, 0.52)), (0, 0, 0), rot_z(0.3), 0)]
    return Shape(parts, spin(rng)), {
        "metal": metal(rng, ("steel", "zinc", "brass", "black")),
        "half": half,
    }


def _ring_face(inst, p, loc):
    """Metal with a stamped ring on the +z face only (so the flipped side differs)."""
    q = inst.params
    _, rho, z = cyl_coords(loc)
    ring = ((z > q["half"] - 0.01) & (np.abs(rho - 0.72) < 0.04)).astype(float)
    spots = smoothstep(0.4, 0.7, inst.noise(p, 5.0, 3)) * (z < -q["half"] + 0.01)
    albedo = np.asarray(q["metal"]) * (1.0 - 0.3 * ring)[:, None]
    albedo = mix(albedo, np.array([0.15, 0.3, 0.45]), 0.5 * spots)
    return Material(albedo, np.full(p.shape[0], 0.75), 35.0, -0.01 * ring, 0.7)


def _nut_shade(inst, hits):
    return shade_parts(inst, hits, {0: _ring_face})


def _washer_sample(rng):
    half = rng.uniform(0.07, 0.12)
    parts = [Part("cylinder", (1.0, half, rng.uniform(0.42, 0.55)), (0, 0, 0), np.eye(3), 0)]
    return Shape(parts, spin(rng)), {"metal": metal(rng, ("steel", "zinc", "copper")), "half": half}


def _gear_sample(rng):
    n = int(rng.integers(14, 25))
    r = 0.8
    parts = [Part("cylinder", (r, 0.12, 0.18), (0, 0, 0), np.eye(3), 0)]
    tooth = math.pi * r / n * 0.55
    for k in range(n):
        a = 2 * math.pi * k / n
        parts.append(
            Part(
                "box", (0.1, tooth, 0.12), (math.cos(a) * 0.88, math.sin(a) * 0.88, 0), rot_z(a), 0
            )
        )
    if rng.random() < 0.7:
        parts.append(Part("cylinder", (0.34, 0.09, 0.18), (0, 0, 0.2), np.eye(3), 0))
    shiny = rng.random() < 0.5
    color = (
        metal(rng) if shiny else pick(rng, [[0.9, 0.9, 0.88], [0.12, 0.12, 0.12], [0.2, 0.4, 0.8]])
    )
    return Shape(parts, spin(rng)), {"metal": color, "shiny": shiny}


def _gear_shade(inst, hits):
    metallic = 0.7 if inst.params["shiny"] else 0.0
    return shade_parts(inst, hits, {0: metal_shader("metal", 0.6, 30.0, metallic)})


# --- cube, dice, eraser, usb stick, sponge ------------------------------------------------------


def _face_of(loc: np.ndarray, size) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """For box points: (face index 0..5 = +x,-x,+y,-y,+z,-z, u, v in [-1, 1] on the face)."""
    rel = loc / np.asarray(size)
    axis = np.argmax(np.abs(rel), axis=1)
    sign = np.take_along_axis(rel, axis[:, None], 1)[:, 0] < 0
    face = axis * 2 + sign
    uv_axes = np.array([[1, 2], [1, 2], [0, 2], [0, 2], [0, 1], [0, 1]])[face]
    u = np.take_along_axis(rel, uv_axes[:, :1], 1)[:, 0]
    v = np.take_along_axis(rel, uv_axes[:, 1:], 1)[:, 0]
    return face, u, v


def _box_rest(rng) -> np.ndarray:
    face_up = [
        np.eye(3),
        rot_x(math.pi / 2),
        rot_x(-math.pi / 2),
        rot_y(math.pi / 2),
        rot_y(-math.pi / 2),
    ]
    return spin(rng) @ face_up[int(rng.integers(len(face_up)))]


def _cube_sample(rng):
    h = 0.55
    colors = np.stack([pick(rng, PLASTICS + [[0.45, 0.65, 0.8]]) for _ in range(6)])
    return Shape([Part("box", (h, h, h))], _box_rest(rng)), {
        "colors": colors,
        "h": h,
        "wood": rng.random() < 0.4,
    }


def _cube_shade(inst, hits):
    q = inst.params
    face, u, v = _face_of(hits.local, (q["h"],) * 3)
    albedo = q["colors"][face]
    if q["wood"]:
        grain = np.sin(hits.local[:, 0] * 40 + 6 * inst.noise(hits.local, 2.0, 4))
        albedo = np.array([0.35, 0.55, 0.72]) * (1.0 + 0.08 * grain)[:, None]
        albedo = mix(
            albedo, q["colors"][face], (np.maximum(np.abs(u), np.abs(v)) < 0.6).astype(float)
        )
    return Material(np.clip(albedo, 0, 1), np.full(hits.count, 0.3), 20.0, np.zeros(hits.count))


_PIPS = {
    1: [(0, 0)],
    2: [(-1, -1), (1, 1)],
    3: [(-1, -1), (0, 0), (1, 1)],
    4: [(-1, -1), (1, -1), (-1, 1), (1, 1)],
    5: [(-1, -1), (1, -1), (0, 0), (-1, 1), (1, 1)],
    6: [(-1, -1), (1, -1), (-1, 0), (1, 0), (-1, 1), (1, 1)],
}


def _dice_sample(rng):
    h = 0.5
    red = rng.random() < 0.3
    params = {
        "h": h,
        "body": jitter(rng, [0.2, 0.15, 0.8] if red else [0.92, 0.92, 0.9], 0.03),
        "pip": np.array([0.92, 0.92, 0.92]) if red else np.array([0.1, 0.1, 0.12]),
    }
    return Shape([Part("box", (h, h, h))], _box_rest(rng)), params


def _dice_shade(inst, hits):
    q = inst.params
    face, u, v = _face_of(hits.local, (q["h"],) * 3)
    values = np.array([2, 5, 3, 4, 1, 6])[face]
    pip = np.zeros(hits.count)
    for value, spots in _PIPS.items():
        sel = values == value
        for sx, sy in spots:
            d = np.hypot(u[sel] - 0.5 * sx, v[sel] - 0.5 * sy)
            pip[sel] = np.maximum(pip[sel], smoothstep(0.19, 0.15, d))
    edge = smoothstep(0.88, 1.0, np.maximum(np.abs(u), np.abs(v)))
    albedo = mix(q["body"], q["pip"], pip) * (1.0 - 0.1 * edge)[:, None]
    return Material(albedo, np.full(hits.count, 0.5), 40.0, -0.015 * pip)


def _eraser_sample(rng):
    size = (0.95, rng.uniform(0.4, 0.5), rng.uniform(0.18, 0.24))
    parts = [
        Part("box", size, (0, 0, 0), np.eye(3), 0),
        Part("box", (0.38, size[1] + 0.015, size[2] + 0.015), (0.3, 0, 0), np.eye(3), 1),
    ]
    params = {
        "rubber": pick(rng, [[0.92, 0.92, 0.92], [0.72, 0.7, 0.95], [0.75, 0.72, 0.65]]),
        "sleeve": pick(rng, PLASTICS),
        "ink": pick(rng, PLASTICS),
        "size": size,
    }
    return Shape(parts, rot_x(math.pi / 2) if rng.random() < 0.2 else np.eye(3)), params


def _eraser_sleeve(inst, p, loc):
    q = inst.params
    top = loc[:, 2] > q["size"][2]
    text = text_mask(inst, (loc[:, 0] + 0.32) / 0.64, (loc[:, 1] + 0.3) / 0.6, 3) * top
    albedo = mix(q["sleeve"], q["ink"], text)
    return Material(albedo, np.full(p.shape[0], 0.3), 25.0, None)


def _eraser_shade(inst, hits):
    return shade_parts(inst, hits, {0: solid("rubber", 0.08, 6.0, 0.06, 30.0), 1: _eraser_sleeve})


def _usb_sample(rng):
    parts = [
        Part("box", (0.58, 0.24, 0.09), (-0.15, 0, 0), np.eye(3), 0),
        Part("box", (0.24, 0.13, 0.045), (0.65, 0, 0), np.eye(3), 1),
        Part("cylinder", (0.1, 0.035, 0.05), (-0.8, 0, 0), np.eye(3), 0),
    ]
    params = {"body": pick(rng, PLASTICS), "ink": jitter(rng, [0.9, 0.9, 0.9]), "steel": metal(rng)}
    return Shape(parts, spin(rng)), params


def _usb_body(inst, p, loc):
    q = inst.params
    top = loc[:, 2] > 0.085
    logo = text_mask(inst, (loc[:, 0] + 0.35) / 0.7, (loc[:, 1] + 0.12) / 0.24, 1) * top
    return Material(mix(q["body"], q["ink"], logo), np.full(p.shape[0], 0.45), 35.0, None)


def _usb_plug(inst, p, loc):
    q = inst.params
    top = loc[:, 2] > 0.04
    holes = ((np.abs(loc[:, 0] - 0.04) % 0.12 < 0.05) & (np.abs(loc[:, 1]) < 0.05) & top).astype(
        float
    )
    albedo = mix(q["steel"], np.array([0.05, 0.05, 0.05]), holes)
    return Material(albedo, np.full(p.shape[0], 0.85), 50.0, -0.01 * holes, 0.75)


def _usb_shade(inst, hits):
    return shade_parts(inst, hits, {0: _usb_body, 1: _usb_plug})


def _sponge_sample(rng):
    parts = [
        Part("box", (0.95, 0.62, 0.24), (0, 0, -0.07), np.eye(3), 0),
        Part("box", (0.95, 0.62, 0.07), (0, 0, 0.24), np.eye(3), 1),
    ]
    params = {
        "foam": pick(rng, [[0.2, 0.8, 0.9], [0.3, 0.6, 0.9], [0.7, 0.5, 0.3]]),
        "pad": jitter(rng, [0.2, 0.45, 0.15], 0.1),
    }
    return Shape(parts, spin(rng)), params


def _sponge_foam(inst, p, loc):
    pore = smoothstep(0.3, 0.7, inst.noise(p, 28.0, 6) + 0.5 * inst.noise(p, 60.0, 7))
    albedo = np.asarray(inst.params["foam"]) * (1.0 - 0.35 * pore)[:, None]
    return Material(albedo, np.full(p.shape[0], 0.03), 4.0, -0.02 * pore)


def _sponge_pad(inst, p, loc):
    fibre = inst.noise(np.stack([p[:, 0] * 40, p[:, 1] * 8, p[:, 2] * 40], 1), 1.0, 8)
    fibre += inst.noise(np.stack([p[:, 0] * 8, p[:, 1] * 40, p[:, 2] * 40], 1), 1.0, 9)
    albedo = np.asarray(inst.params["pad"]) * (1.0 + 0.3 * fibre)[:, None]
    return Material(np.clip(albedo, 0, 1), np.full(p.shape[0], 0.05), 5.0, 0.01 * fibre)


def _sponge_shade(inst, hits):
    return shade_parts(inst, hits, {0: _sponge_foam, 1: _sponge_pad})


# --- cable, tape roll, bottle cap, spool --------------------------------------------------------


def _cable_sample(rng):
    xs = np.linspace(-0.95, 0.75, 40)
    ys = np.zeros_like(xs)
    for _ in range(3):
        ys += rng.uniform(0.08, 0.22) * np.sin(xs * rng.uniform(2.0, 5.0) + rng.uniform(0, 6.3))
    r = rng.uniform(0.03, 0.045)
    pts = np.stack([xs, ys - ys.mean(), np.full_like(xs, r)], 1)
    parts = chain(pts, r, tag=0)
    tangent = pts[-1] - pts[-2]
    tangent /= np.linalg.norm(tangent)
    rot = rot_z(math.atan2(tangent[1], tangent[0]))
    parts.append(Part("box", (0.1, 0.06, 0.045), tuple(pts[-1] + tangent * 0.1), rot, 1))
    parts.append(Part("box", (0.06, 0.045, 0.02), tuple(pts[-1] + tangent * 0.26), rot, 2))
    params = {
        "rubber": pick(rng, [[0.1, 0.1, 0.1], [0.9, 0.9, 0.9], [0.5, 0.5, 0.5], [0.6, 0.3, 0.1]]),
        "steel": metal(rng),
    }
    return Shape(parts, np.eye(3)), params


def _cable_shade(inst, hits):
    shaders = {
        0: solid("rubber", 0.35, 25.0),
        1: solid("rubber", 0.3, 20.0),
        2: metal_shader("steel"),
    }
    return shade_parts(inst, hits, shaders)


def _tape_sample(rng):
    half, r_in = rng.uniform(0.22, 0.34), rng.uniform(0.6, 0.7)
    parts = [Part("cylinder", (1.0, half, r_in), (0, 0, 0), np.eye(3), 0)]
    tape = pick(
        rng,
        [[0.55, 0.56, 0.56], [0.6, 0.8, 0.85], [0.1, 0.1, 0.1], [0.8, 0.5, 0.2], [0.2, 0.2, 0.8]],
    )
    params = {
        "tape": tape,
        "core": jitter(rng, [0.35, 0.5, 0.62]),
        "half": half,
        "r_in": r_in,
        "glossy": rng.random() < 0.5,
    }
    return Shape(parts, spin(rng)), params


def _tape_shade(inst, hits):
    q = inst.params
    ang, rho, z = cyl_coords(hits.local)
    face = np.abs(z) > q["half"] - 1e-3
    core = (rho < q["r_in"] + 0.07) | (rho < q["r_in"] + 1e-3)
    layers = np.sin(rho * 240.0 + 3 * inst.noise(hits.local, 3.0, 2))
    albedo = np.asarray(q["tape"]) * (1.0 + 0.05 * layers * face)[:, None]
    albedo = np.where(core[:, None], q["core"], albedo)
    stamp = text_mask(inst, (ang + math.pi) / (2 * math.pi), (rho - q["r_in"]) / 0.07, 1)
    albedo = mix(albedo, np.array([0.2, 0.2, 0.4]), stamp * core * (z > 0) * face)
    spec = np.where(core, 0.05, 0.6 if q["glossy"] else 0.2)
    return Material(np.clip(albedo, 0, 1), spec, 40.0, None)


def _cap_sample(rng):
    half = rng.uniform(0.3, 0.4)
    parts = [Part("cylinder", (1.0, half, 0.9, -half + 0.12), (0, 0, 0), rot_x(math.pi), 0)]
    params = {
        "color": pick(rng, PLASTICS),
        "liner": jitter(rng, [0.85, 0.85, 0.82]),
        "logo": pick(rng, PLASTICS),
        "half": half,
    }
    return Shape(parts, spin(rng)), params


def _cap_shade(inst, hits):
    q = inst.params
    ang, rho, z = cyl_coords(hits.local)
    inside = rho < 0.89
    top = z < -q["half"] + 1e-3  # part -z: the closed top (the part is turned over)
    knurl = np.cos(ang * 70.0) * (np.abs(rho - 1.0) < 1e-3)
    albedo = np.where((inside & (z > -q["half"] + 0.1))[:, None], q["liner"], q["color"]).astype(
        float
    )
    logo = smoothstep(0.45, 0.42, rho) * top
    albedo = mix(albedo, q["logo"], logo * (1.0 - smoothstep(0.2, 0.18, rho)))
    return Material(albedo, np.full(hits.count, 0.5), 40.0, 0.015 * knurl)


def _spool_sample(rng):
    parts = [
        Part("cylinder", (0.45, 0.56, 0.14), (0, 0, 0), np.eye(3), 0),
        Part("cylinder", (0.75, 0.07, 0.14), (0, 0, 0.6), np.eye(3), 1),
        Part("cylinder", (0.75, 0.07, 0.14), (0, 0, -0.6), np.eye(3), 1),
    ]
    params = {
        "thread": pick(rng, PLASTICS),
        "flange": pick(rng, [[0.35, 0.55, 0.72], [0.9, 0.9, 0.9], [0.1, 0.1, 0.1]]),
        "label": jitter(rng, [0.9, 0.9, 0.85]),
    }
    rest = rot_x(math.pi / 2) @ rot_z(rng.uniform(0, 6.3)) if rng.random() < 0.3 else spin(rng)
    return Shape(parts, rest), params


def _spool_thread(inst, p, loc):
    _, rho, z = cyl_coords(loc)
    lines = np.sin(z * 260.0 + 2 * inst.noise(p, 4.0, 3))
    albedo = np.asarray(inst.params["thread"]) * (1.0 + 0.12 * lines)[:, None]
    core = rho < 0.2
    albedo = np.where(core[:, None], inst.params["flange"], albedo)
    return Material(np.clip(albedo, 0, 1), np.full(p.shape[0], 0.25), 15.0, 0.004 * lines)


def _spool_flange(inst, p, loc):
    q = inst.params
    _, rho, z = cyl_coords(loc)
    label = (p[:, 2] > 0.66) & (rho > 0.2) & (rho < 0.55)
    text = text_mask(inst, (loc[:, 0] + 0.3) / 0.6, (loc[:, 1] + 0.15) / 0.3, 2) * label
    albedo = np.where(label[:, None], q["label"], q["flange"]).astype(float)
    albedo = mix(albedo, np.array([0.15, 0.15, 0.15]), text)
    return Material(albedo, np.full(p.shape[0], 0.35), 25.0, None)


def _spool_shade(inst, hits):
    return shade_parts(inst, hits, {0: _spool_thread, 1: _spool_flange})


# --- key, wrench, padlock ----------------------------------------------------------------------


def _key_sample(rng):
    parts = [
        Part("cylinder", (0.32, 0.035, 0.1), (-0.65, 0, 0), np.eye(3), 0),
        Part("box", (0.06, 0.12, 0.035), (-0.3, 0, 0), np.eye(3), 0),
        Part("box", (0.52, 0.075, 0.03), (0.22, 0, 0), np.eye(3), 0),
    ]
    for k in range(int(rng.integers(4, 7))):
        depth = rng.uniform(0.02, 0.08)
        parts.append(
            Part("box", (0.045, depth, 0.03), (-0.05 + 0.13 * k, -0.075 - depth, 0), np.eye(3), 0)
        )
    params = {"metal": metal(rng, ("brass", "steel", "zinc"))}
    return Shape(parts, spin(rng)), params


def _key_shade(inst, hits):
    p = hits.obj
    groove = ((p[:, 2] > 0.02) & (np.abs(p[:, 1] - 0.02) < 0.012) & (p[:, 0] > -0.2)).astype(float)
    albedo = np.asarray(inst.params["metal"]) * (1.0 - 0.35 * groove)[:, None]
    streak = inst.noise(p * [3, 30, 3], 1.0, 13)
    albedo = albedo * (1.0 + 0.05 * streak)[:, None]
    return Material(albedo, np.full(hits.count, 0.8), 40.0, -0.01 * groove, 0.7)


def _wrench_sample(rng):
    parts = [
        Part("box", (0.52, 0.085, 0.03), (0, 0, 0), np.eye(3), 0),
        Part("cylinder", (0.22, 0.04, 0.12), (0.72, 0, 0), np.eye(3), 0),
        Part("cylinder", (0.19, 0.04, 0.1), (-0.72, 0, 0), np.eye(3), 0),
    ]
    return Shape(parts, spin(rng)), {"metal": metal(rng, ("steel",))}


def _wrench_shade(inst, hits):
    p = hits.obj
    stamp = text_mask(inst, (p[:, 0] + 0.35) / 0.7, (p[:, 1] + 0.05) / 0.1, 1) * (p[:, 2] > 0.025)
    albedo = np.asarray(inst.params["metal"]) * (1.0 - 0.4 * stamp)[:, None]
    streak = inst.noise(p * [30, 3, 3], 1.0, 13)
    return Material(
        albedo * (1 + 0.05 * streak)[:, None], np.full(hits.count, 0.9), 70.0, None, 0.85
    )


def _padlock_sample(rng):
    parts = [Part("box", (0.5, 0.4, 0.17), (0, 0.28, 0), np.eye(3), 0)]
    ts = np.linspace(0, math.pi, 14)
    arc = np.stack([0.3 * np.cos(ts), -0.12 - 0.38 * np.sin(ts), np.zeros_like(ts)], 1)
    legs = [
        np.array([[0.3, 0.0, 0.0], [0.3, -0.12, 0.0]]),
        np.array([[-0.3, -0.12, 0.0], [-0.3, 0.0, 0.0]]),
    ]
    parts += chain(np.concatenate([legs[0], arc[1:-1], legs[1]]), 0.065, tag=1)
    shiny = rng.random() < 0.7
    params = {
        "body": metal(rng, ("brass", "steel")) if shiny else pick(rng, PLASTICS),
        "steel": metal(rng, ("steel",)),
        "shiny": float(shiny),
    }
    return Shape(parts, spin(rng)), params


def _padlock_body(inst, p, loc):
    q = inst.params
    front = loc[:, 2] > 0.165
    x, y = loc[:, 0], loc[:, 1]
    hole = (
        (np.hypot(x, y + 0.05) < 0.07) | ((np.abs(x) < 0.025) & (y > -0.05) & (y < 0.13))
    ) & front
    back = loc[:, 2] < -0.165
    text = text_mask(inst, (x + 0.35) / 0.7, (y + 0.2) / 0.4, 3) * back
    albedo = mix(np.asarray(q["body"]), np.array([0.05, 0.05, 0.05]), hole.astype(float))
    albedo = mix(albedo, np.asarray(q["body"]) * 0.6, text)
    return Material(albedo, np.full(p.shape[0], 0.7), 35.0, -0.02 * hole, 0.5 * q["shiny"])


def _padlock_shade(inst, hits):
    return shade_parts(inst, hits, {0: _padlock_body, 1: metal_shader("steel", 0.9, 60.0)})


# --- tennis ball -------------------------------------------------------------------------------


def _ball_sample(rng):
    params = {
        "felt": jitter(rng, [0.2, 0.85, 0.78], 0.06),
        "seam": jitter(rng, [0.85, 0.88, 0.88], 0.03),
    }
    rest = rot_x(rng.uniform(0, 6.3)) @ rot_y(rng.uniform(0, 6.3))
    return Shape([Part("ellipsoid", (1.0, 1.0, 1.0))], rest), params


def _ball_shade(inst, hits):
    p = hits.obj
    g = p[:, 2] - 0.9 * (p[:, 0] ** 2 - p[:, 1] ** 2)
    seam = smoothstep(0.05, 0.025, np.abs(g))
    fuzz = inst.noise(p, 70.0, 6) + 0.6 * inst.noise(p, 150.0, 7)
    albedo = np.asarray(inst.params["felt"]) * (1.0 + 0.12 * fuzz)[:, None]
    albedo = mix(albedo, inst.params["seam"], seam)
    return Material(
        np.clip(albedo, 0, 1), np.full(hits.count, 0.04), 4.0, 0.006 * fuzz - 0.01 * seam
    )


UNKNOWN = (
    KindDef("mug", 1.25, _mug_sample, _mug_shade),
    KindDef("screwdriver", 1.8, _screwdriver_sample, _screwdriver_shade),
    KindDef("bolt", 0.75, _bolt_sample, _bolt_shade),
    KindDef("nut", 0.38, _nut_sample, _nut_shade),
    KindDef("cube", 0.6, _cube_sample, _cube_shade),
    KindDef("cable", 1.9, _cable_sample, _cable_shade),
    KindDef("tape_roll", 1.0, _tape_sample, _tape_shade),
    KindDef("gear", 0.8, _gear_sample, _gear_shade),
    KindDef("bottle_cap", 0.42, _cap_sample, _cap_shade),
    KindDef("battery", 0.62, _battery_sample, _battery_shade),
    KindDef("key", 0.7, _key_sample, _key_shade),
    KindDef("wrench", 1.5, _wrench_sample, _wrench_shade),
    KindDef("pen", 1.45, _pen_sample, _pen_shade),
    KindDef("washer", 0.42, _washer_sample, _nut_shade),
    KindDef("eraser", 0.62, _eraser_sample, _eraser_shade),
    KindDef("usb_stick", 0.62, _usb_sample, _usb_shade),
    KindDef("sponge", 1.1, _sponge_sample, _sponge_shade),
    KindDef("padlock", 0.72, _padlock_sample, _padlock_shade),
    KindDef("tennis_ball", 0.68, _ball_sample, _ball_shade),
    KindDef("dice", 0.35, _dice_sample, _dice_shade),
    KindDef("spool", 0.6, _spool_sample, _spool_shade),
    KindDef("marker", 1.3, _marker_sample, _marker_shade),
)
for _kind in UNKNOWN:
    register(_kind)
