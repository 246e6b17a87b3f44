"""What a photo shows: a procedural object instance or one real object's cut-outs."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from ml.sim.cutouts import Cutout, CutoutLibrary, cutout_sprite
from ml.sim.lighting import Lighting
from ml.sim.objects import (
    SIDES,
    ObjectInstance,
    Sprite,
    View,
    kind_def,
    render_object,
    sample_instance,
)

_REGISTERED_SIZE = 1.2  # relative size of a cut-out whose class is no procedural kind


@dataclass
class Subject:
    """One physical object: ``instance`` (procedural) or ``views`` of a real one in ``library``."""

    class_name: str
    size: float  # typical longest extent relative to an apple
    instance: ObjectInstance | None = None
    views: tuple[Cutout, ...] = ()
    library: CutoutLibrary | None = None

    @property
    def is_cutout(self) -> bool:
        return self.instance is None


def procedural_subject(kind: str, rng: np.random.Generator) -> Subject:
    """A fresh instance of procedural ``kind``."""
    return Subject(kind, kind_def(kind).size, instance=sample_instance(kind, rng))


def cutout_subject(
    library: CutoutLibrary, name: str, rng: np.random.Generator, class_name: str | None = None
) -> Subject:
    """A real object from ``library``: ``name`` is an instance id or a class (one instance of it
    is drawn)."""
    if name in library.instances():
        instance = name
    elif name in library.classes:
        options = library.instances(name)
        instance = options[int(rng.integers(len(options)))]
    else:
        raise KeyError(f"{name!r} is neither a class nor an instance of the cut-out library")
    views = library.views(instance)
    cls = class_name or views[0].class_name
    try:
        size = kind_def(cls).size
    except KeyError:
        size = _REGISTERED_SIZE
    return Subject(cls, size, views=views, library=library)


def side_views(subject: Subject, side: str) -> tuple[Cutout, ...]:
    """Cut-outs that show ``side``: azimuth in [0, 180) for the front, [180, 360) for the back
    (all of them when the azimuth is unknown or one half is empty)."""
    if side not in SIDES:
        raise ValueError(f"side must be one of {SIDES}")
    known = [v for v in subject.views if v.azimuth_deg is not None]
    half = [v for v in known if (v.azimuth_deg % 360 < 180) == (side == "front")]
    return tuple(half) if half else subject.views


def render_subject(
    subject: Subject,
    view: View,
    size_px: float,
    light: Lighting,
    roll_deg: float,
    rng: np.random.Generator,
    cutout: Cutout | None = None,
    mirror: bool = False,
) -> tuple[Sprite, float, float]:
    """Render ``subject`` for a photo whose sprite will be turned by ``roll_deg``.

    Cut-outs use ``cutout`` (else a random view of ``view.side``) and ignore the view angles.
    Returns (sprite, azimuth_deg, elevation_deg) of the view actually shown.
    """
    direction = light.direction(roll_deg)
    if subject.instance is not None:
        sprite = render_object(subject.instance, view, size_px, direction, light.ambient)
        return sprite, view.azimuth_deg, view.elevation_deg
    if cutout is None:
        options = side_views(subject, view.side)
        cutout = options[int(rng.integers(len(options)))]
    assert subject.library is not None
    sprite = cutout_sprite(
        subject.library.load(cutout), size_px, direction, light.paper_shading(), mirror
    )
    azimuth = math.nan if cutout.azimuth_deg is None else cutout.azimuth_deg
    elevation = math.nan if cutout.elevation_deg is None else cutout.elevation_deg
    return sprite, azimuth, elevation
