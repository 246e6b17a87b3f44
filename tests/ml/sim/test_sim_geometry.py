"""The ray caster: silhouettes, normals, holes and cavities."""

from __future__ import annotations

import math

import numpy as np

from ml.sim.geometry import Part, raycast, rot_x


def _mask(hits, shape):
    m = np.zeros(shape, dtype=bool)
    m[hits.index] = True
    return m


def test_sphere_area_and_normals():
    hits = raycast([Part("ellipsoid", (1.0, 1.0, 1.0))], np.eye(3), 40.0, (100, 100), (50, 50))
    assert abs(hits.count - math.pi * 40**2) / (math.pi * 40**2) < 0.02
    centre = np.nonzero((hits.index[0] == 50) & (hits.index[1] == 50))[0][0]
    assert np.allclose(hits.normal[centre], [0, 0, 1], atol=0.03)
    right = np.nonzero((hits.index[0] == 50) & (hits.index[1] == 89))[0][0]
    assert hits.normal[right][0] > 0.9  # the rim faces sideways
    assert np.allclose(np.linalg.norm(hits.normal, axis=1), 1.0)


def test_through_hole_shows_nothing_but_a_cup_has_a_floor():
    ring = raycast([Part("cylinder", (1.0, 0.3, 0.5))], np.eye(3), 30.0, (80, 80), (40, 40))
    cup = raycast([Part("cylinder", (1.0, 0.3, 0.5, -0.2))], np.eye(3), 30.0, (80, 80), (40, 40))
    assert not _mask(ring, (80, 80))[40, 40]
    assert _mask(cup, (80, 80))[40, 40]
    assert _mask(ring, (80, 80))[40, 40 + 22]  # the ring's face between r_in and r


def test_box_top_view_area_and_tilt_shows_a_side():
    part = Part("box", (1.0, 0.5, 0.25))
    top = raycast([part], np.eye(3), 20.0, (80, 80), (40, 40))
    assert abs(top.count - 40 * 20) <= 2 * (40 + 20)
    tilted = raycast([part], rot_x(0.6), 20.0, (80, 80), (40, 40))
    faces = {tuple(np.round(n, 2)) for n in tilted.normal}
    assert len(faces) == 2  # top and one side


def test_nearest_part_wins():
    parts = [
        Part("ellipsoid", (1, 1, 1), tag=0),
        Part("ellipsoid", (0.3, 0.3, 0.3), (0, 0, 1.0), tag=1),
    ]
    hits = raycast(parts, np.eye(3), 30.0, (70, 70), (35, 35))
    centre = np.nonzero((hits.index[0] == 35) & (hits.index[1] == 35))[0][0]
    assert hits.tag[centre] == 1
