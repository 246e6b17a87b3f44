"""A tiny orthographic ray caster for objects built from solid parts.

An object is a union of :class:`Part` s (ellipsoids, capped cylinders with an optional hole or
cavity, boxes and regular prisms) in its own *object frame* (units: about 1 = half the object's
longest extent). :func:`raycast` renders the union as seen by the camera and returns, per pixel,
which part is visible, its camera-frame normal and the surface point in the part's and the
object's frame, so materials can be evaluated as solid (3D) textures: a stem stays on the apple
when the camera moves around it.

Camera frame: x to the right, y down (image rows), z towards the camera. A point of the object
frame maps to the camera frame by ``R @ p``; the image of camera point (x, y, z) is the pixel
(cx + x*s, cy + y*s), ``s`` pixels per object unit.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

_EPS = 1e-9


def rot_x(a: float) -> np.ndarray:
    """3x3 rotation by ``a`` radians about x."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rot_y(a: float) -> np.ndarray:
    """3x3 rotation by ``a`` radians about y."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rot_z(a: float) -> np.ndarray:
    """3x3 rotation by ``a`` radians about z."""
    c, s = math.cos(a), math.sin(a)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def frame_along(direction: np.ndarray) -> np.ndarray:
    """A rotation whose third column (the part's z axis) points along ``direction``."""
    z = np.asarray(direction, dtype=np.float64)
    z = z / np.linalg.norm(z)
    helper = np.array([0.0, 0.0, 1.0]) if abs(z[2]) < 0.9 else np.array([1.0, 0.0, 0.0])
    x = np.cross(helper, z)
    x /= np.linalg.norm(x)
    return np.stack([x, np.cross(z, x), z], axis=1)


@dataclass(frozen=True)
class Part:
    """One solid. ``shape`` and ``size``:

    - ``"ellipsoid"``: (a, b, c) semi-axes along the part's x, y, z.
    - ``"cylinder"``: (r, half_height, r_in, floor_z), axis z. ``r_in > 0`` bores a hole of that
      radius; ``floor_z > -half_height`` closes it with a floor at that z (a cup).
    - ``"box"``: (hx, hy, hz) half sizes.
    - ``"prism"``: (n_sides, apothem, half_height, r_in): a regular polygon extruded along z,
      optionally with a round hole (a nut).

    ``center`` is in the object frame, ``rot`` maps part axes to object axes, ``tag`` names the
    material the object's shader gives the part.
    """

    shape: str
    size: tuple[float, ...]
    center: tuple[float, float, float] = (0.0, 0.0, 0.0)
    rot: np.ndarray = field(default_factory=lambda: np.eye(3))
    tag: int = 0

    def radius(self) -> float:
        """Radius of a sphere about ``center`` that holds the part."""
        if self.shape == "ellipsoid":
            return float(max(self.size))
        if self.shape == "cylinder":
            return math.hypot(self.size[0], self.size[1])
        if self.shape == "box":
            return float(np.linalg.norm(self.size))
        n, apothem, half = self.size[0], self.size[1], self.size[2]
        return math.hypot(apothem / math.cos(math.pi / n), half)

    def z_extent(self, rot: np.ndarray) -> float:
        """Half extent of the part along the table normal once the object is turned by ``rot``."""
        a = rot @ self.rot  # part axes -> table axes
        up = a[2]  # each part axis' component along table z
        if self.shape == "ellipsoid":
            return float(np.sqrt(np.sum((up * np.asarray(self.size)) ** 2)))
        if self.shape == "cylinder":
            r, half = self.size[0], self.size[1]
            return float(abs(up[2]) * half + r * math.sqrt(max(0.0, 1.0 - up[2] ** 2)))
        if self.shape == "box":
            return float(np.sum(np.abs(up) * np.asarray(self.size)))
        return self.radius()


@dataclass
class Hits:
    """Per visible pixel (M of them, row-major order of ``index``) results of :func:`raycast`."""

    index: tuple[np.ndarray, np.ndarray]  # (rows, cols) of the visible pixels in the canvas
    part: np.ndarray  # (M,) int index into the part list
    tag: np.ndarray  # (M,) int the part's tag
    normal: np.ndarray  # (M, 3) unit normals, camera frame
    local: np.ndarray  # (M, 3) surface point in the part's frame
    obj: np.ndarray  # (M, 3) surface point in the object frame
    scale: float  # pixels per object unit

    @property
    def count(self) -> int:
        return int(self.part.shape[0])


def _pick(cands: list[tuple[np.ndarray, np.ndarray, np.ndarray]], m: int):
    """The nearest (largest t) valid candidate per pixel: (t, hit, normal)."""
    ts = np.full((len(cands), m), -np.inf)
    for k, (t, ok, _) in enumerate(cands):
        ts[k] = np.where(ok, t, -np.inf)
    best = np.argmax(ts, axis=0)
    t = ts[best, np.arange(m)]
    normal = np.zeros((m, 3))
    for k, (_, _, n) in enumerate(cands):
        sel = best == k
        normal[sel] = np.broadcast_to(n, (m, 3))[sel] if n.ndim == 1 else n[sel]
    return t, np.isfinite(t), normal


def _ellipsoid(o, d, size):
    ax = np.asarray(size)
    o2, d2 = o / ax, d / ax
    a = float(d2 @ d2)
    b = 2.0 * (o2 @ d2)
    c = np.einsum("ij,ij->i", o2, o2) - 1.0
    disc = b * b - 4 * a * c
    t = (-b + np.sqrt(np.maximum(disc, 0.0))) / (2 * a)
    p = o + t[:, None] * d
    return [(t, disc >= 0, p / ax**2)]


def _wall(o, d, r, z_lo, z_hi, inner):
    """Both roots of a cylinder wall of radius r, valid where z_lo <= z <= z_hi."""
    a = d[0] ** 2 + d[1] ** 2
    if a < _EPS:
        return []
    b = 2.0 * (o[:, 0] * d[0] + o[:, 1] * d[1])
    c = o[:, 0] ** 2 + o[:, 1] ** 2 - r * r
    disc = b * b - 4 * a * c
    sq = np.sqrt(np.maximum(disc, 0.0))
    out = []
    for sign in (-1.0, 1.0) if inner else (1.0,):
        t = (-b + sign * sq) / (2 * a)
        p = o + t[:, None] * d
        ok = (disc >= 0) & (p[:, 2] >= z_lo) & (p[:, 2] <= z_hi)
        n = np.stack([p[:, 0], p[:, 1], np.zeros_like(t)], axis=1) / r
        out.append((t, ok, -n if inner else n))
    return out


def _disc(o, d, z, r_lo, r_hi, nz):
    if abs(d[2]) < _EPS:
        return []
    t = (z - o[:, 2]) / d[2]
    rho2 = (o[:, 0] + t * d[0]) ** 2 + (o[:, 1] + t * d[1]) ** 2
    return [(t, (rho2 <= r_hi * r_hi) & (rho2 >= r_lo * r_lo), np.array([0.0, 0.0, nz]))]


def _cylinder(o, d, size):
    r, half = size[0], size[1]
    r_in = size[2] if len(size) > 2 else 0.0
    floor = max(size[3], -half) if len(size) > 3 else -half
    cands = _wall(o, d, r, -half, half, inner=False) + _disc(o, d, half, r_in, r, 1.0)
    if r_in > 0:
        cands += _wall(o, d, r_in, floor, half, inner=True)
        if floor > -half:
            cands += _disc(o, d, floor, 0.0, r_in, 1.0) + _disc(o, d, -half, 0.0, r, -1.0)
        else:
            cands += _disc(o, d, -half, r_in, r, -1.0)
    else:
        cands += _disc(o, d, -half, 0.0, r, -1.0)
    return cands


def _convex(o, d, normals, offsets):
    """Entry point (largest t) of the ray into {p : normals @ p <= offsets}."""
    m = o.shape[0]
    nd = normals @ d
    no = o @ normals.T  # (m, k)
    upper = np.full(m, np.inf)
    lower = np.full(m, -np.inf)
    which = np.zeros(m, dtype=np.int64)
    inside = np.ones(m, dtype=bool)
    for k in range(normals.shape[0]):
        if nd[k] > _EPS:
            tk = (offsets[k] - no[:, k]) / nd[k]
            better = tk < upper
            which[better] = k
            upper = np.minimum(upper, tk)
        elif nd[k] < -_EPS:
            lower = np.maximum(lower, (offsets[k] - no[:, k]) / nd[k])
        else:
            inside &= no[:, k] <= offsets[k]
    ok = inside & (upper >= lower) & np.isfinite(upper)
    return upper, ok, normals[which]


def _box(o, d, size):
    normals = np.array([[1, 0, 0], [-1, 0, 0], [0, 1, 0], [0, -1, 0], [0, 0, 1], [0, 0, -1.0]])
    offsets = np.repeat(np.asarray(size, dtype=np.float64), 2)
    return [_convex(o, d, normals, offsets)]


def _prism(o, d, size):
    n, apothem, half, r_in = int(size[0]), size[1], size[2], size[3]
    ang = np.arange(n) * 2 * math.pi / n
    sides = np.stack([np.cos(ang), np.sin(ang), np.zeros(n)], axis=1)
    normals = np.concatenate([sides, [[0, 0, 1.0], [0, 0, -1.0]]])
    offsets = np.concatenate([np.full(n, apothem), [half, half]])
    t, ok, nrm = _convex(o, d, normals, offsets)
    if r_in <= 0:
        return [(t, ok, nrm)]
    p = o + np.where(ok, t, 0.0)[:, None] * d
    ok &= p[:, 0] ** 2 + p[:, 1] ** 2 >= r_in * r_in
    return [(t, ok, nrm)] + _wall(o, d, r_in, -half, half, inner=True)


_SHAPES = {"ellipsoid": _ellipsoid, "cylinder": _cylinder, "box": _box, "prism": _prism}


def canvas_bounds(parts: list[Part], rot: np.ndarray, scale: float, margin: float = 2.0):
    """(x0, y0, x1, y1) in pixels, relative to the object origin, that hold every part."""
    lo = np.array([np.inf, np.inf])
    hi = -lo
    for part in parts:
        c = (rot @ np.asarray(part.center))[:2] * scale
        r = part.radius() * scale
        lo = np.minimum(lo, c - r)
        hi = np.maximum(hi, c + r)
    return lo[0] - margin, lo[1] - margin, hi[0] + margin, hi[1] + margin


def raycast(
    parts: list[Part], rot: np.ndarray, scale: float, shape: tuple[int, int], origin_px
) -> Hits:
    """Render the union of ``parts`` turned by ``rot`` (object -> camera) into a canvas.

    ``shape`` = (height, width) of the canvas, ``origin_px`` = (x, y) pixel of the object origin,
    ``scale`` = pixels per object unit. Returns :class:`Hits` for the visible pixels.
    """
    h, w = shape
    depth = np.full((h, w), -np.inf)
    part_id = np.full((h, w), -1, dtype=np.int32)
    normal = np.zeros((h, w, 3))
    local = np.zeros((h, w, 3))
    cx, cy = origin_px
    for k, part in enumerate(parts):
        a = rot @ part.rot  # part -> camera
        c = rot @ np.asarray(part.center, dtype=np.float64)
        r = part.radius() * scale
        x0 = max(0, int(math.floor(cx + c[0] * scale - r)))
        x1 = min(w, int(math.ceil(cx + c[0] * scale + r)) + 1)
        y0 = max(0, int(math.floor(cy + c[1] * scale - r)))
        y1 = min(h, int(math.ceil(cy + c[1] * scale + r)) + 1)
        if x1 <= x0 or y1 <= y0:
            continue
        cols = np.arange(x0, x1)
        rows_ = np.arange(y0, y1)
        xs = np.broadcast_to(cols, (y1 - y0, x1 - x0))
        ys = np.broadcast_to(rows_[:, None], (y1 - y0, x1 - x0))
        u = (xs.ravel() + 0.5 - cx) / scale - c[0]
        v = (ys.ravel() + 0.5 - cy) / scale - c[1]
        # part-frame ray o + t*d, t = camera-frame depth: a.T @ ((u, v, t) - c)
        o = u[:, None] * a[0] + v[:, None] * a[1] - c[2] * a[2]
        d = a[2].copy()  # a.T @ e_z
        t, ok, n_part = _pick(_SHAPES[part.shape](o, d, part.size), o.shape[0])
        roi_depth = depth[y0:y1, x0:x1].ravel()
        win = ok & (t > roi_depth)
        if not win.any():
            continue
        rows, cols = ys.ravel()[win], xs.ravel()[win]
        depth[rows, cols] = t[win]
        part_id[rows, cols] = k
        n_cam = n_part[win] @ a.T
        normal[rows, cols] = n_cam / np.linalg.norm(n_cam, axis=1, keepdims=True)
        local[rows, cols] = o[win] + t[win][:, None] * d
    index = np.nonzero(part_id >= 0)
    pid = part_id[index]
    loc = local[index]
    obj = np.zeros_like(loc)
    tags = np.zeros(pid.shape[0], dtype=np.int32)
    for k, part in enumerate(parts):
        sel = pid == k
        if sel.any():
            obj[sel] = loc[sel] @ part.rot.T + np.asarray(part.center)
            tags[sel] = part.tag
    return Hits(index, pid, tags, normal[index], loc, obj, scale)
