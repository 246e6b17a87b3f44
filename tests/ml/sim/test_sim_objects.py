"""Object kinds: every kind renders, instances vary, views and sides change the appearance."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from ml.sim import KNOWN_KINDS, UNKNOWN_KINDS, View, render_object, sample_instance
from ml.sim.rng import make_rng

LIGHT = np.array([0.5, -0.4, 0.77]) / np.linalg.norm([0.5, -0.4, 0.77])
REQUIRED = {"apple", "tomato", "lime", "lemon", "kiwi", "banana", "pear", "orange", "plum", "ficus"}


def _render(kind, view=View(), seed=0, size=48.0):
    return render_object(sample_instance(kind, make_rng(seed, kind)), view, size, LIGHT, 0.4)


def _thumb(sprite, n=24):
    return cv2.resize(sprite.color, (n, n), interpolation=cv2.INTER_AREA)


def test_kind_lists():
    assert REQUIRED <= set(KNOWN_KINDS)
    assert len(UNKNOWN_KINDS) >= 20
    assert not set(KNOWN_KINDS) & set(UNKNOWN_KINDS)
    assert {"mug", "screwdriver", "bolt", "nut", "cube", "cable", "tape_roll", "gear"} <= set(
        UNKNOWN_KINDS
    )


@pytest.mark.parametrize("kind", KNOWN_KINDS + UNKNOWN_KINDS)
def test_every_kind_renders_at_its_size(kind):
    sprite = _render(kind)
    ys, xs = np.nonzero(sprite.alpha > 0.5)
    assert ys.size > 30
    extent = max(xs.max() - xs.min(), ys.max() - ys.min()) + 1
    assert 0.3 * 48 <= extent <= 1.1 * 48
    assert np.isfinite(sprite.color).all() and sprite.color.min() >= 0
    assert sprite.height_px > 0
    inside = sprite.color[sprite.alpha > 0.99]
    assert inside.std() > 0.02 * inside.mean()  # shaded and textured, not a flat fill


@pytest.mark.parametrize("kind", KNOWN_KINDS + ("mug", "bottle_cap", "sponge", "key", "battery"))
def test_back_side_looks_different(kind):
    front = _render(kind, View(0, 75, 30, "front"), size=64)
    back = _render(kind, View(0, 75, 30, "back"), size=64)
    again = _render(kind, View(0, 75, 30, "front"), size=64)
    assert np.array_equal(front.color, again.color)
    assert np.abs(_thumb(front) - _thumb(back)).mean() > 0.008


def test_camera_position_changes_the_view():
    top = _render("apple", View(0, 90, 0), size=64)
    low = _render("apple", View(0, 45, 0), size=64)
    around = _render("apple", View(120, 45, 0), size=64)
    assert np.abs(_thumb(top) - _thumb(low)).mean() > 0.01
    assert np.abs(_thumb(low) - _thumb(around)).mean() > 0.01


def test_instances_of_a_kind_vary():
    sprites = [_render("apple", seed=s) for s in range(4)]
    means = [s.color[s.alpha > 0.99].mean(axis=0) for s in sprites]
    sizes = [int((s.alpha > 0.5).sum()) for s in sprites]
    assert len({tuple(np.round(m, 3)) for m in means}) == 4
    assert max(np.abs(means[0] - m).max() for m in means[1:]) > 0.02 or len(set(sizes)) > 1


def test_highlight_sits_towards_the_light():
    for light in (LIGHT, LIGHT * [-1, -1, 1]):
        sprite = render_object(sample_instance("tomato", make_rng(3)), View(), 64, light, 0.4)
        grey = sprite.color.mean(axis=2)
        ys, xs = np.nonzero(grey >= np.quantile(grey[sprite.alpha > 0.99], 0.98))
        ox, oy = sprite.origin
        offset = np.array([xs.mean() - ox, ys.mean() - oy])
        assert offset @ light[:2] > 0


def test_unknown_kind_is_a_key_error():
    with pytest.raises(KeyError, match="unknown object kind"):
        sample_instance("unicorn", make_rng(0))
