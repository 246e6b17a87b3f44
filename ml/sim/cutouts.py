"""Real photographed objects cut out with their masks, for compositing into simulated scenes.

A :class:`CutoutLibrary` indexes image + mask pairs on disk (nothing is copied) and loads them
on demand. :func:`load_eth80` reads the ETH-80 layout
``<category>/<instance>/<instance>-<elevation>-<azimuth>.png`` with masks in
``<category>/<instance>/masks/<same name>.png`` (foreground = mask > 127, blue cloth
background). :meth:`CutoutLibrary.from_folder` reads any folder of images with masks in a
``masks/`` folder beside them.
"""

from __future__ import annotations

import re
from collections import OrderedDict
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from ml.sim.objects import Sprite

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".bmp")
_ETH80_NAME = re.compile(r"^(?P<instance>.+)-(?P<elev>\d{3})-(?P<azim>\d{3})$")


@dataclass(frozen=True)
class Cutout:
    """One photo of a real object and its mask (paths), with what is known about the view."""

    image: Path
    mask: Path
    class_name: str
    instance: str
    elevation_deg: float | None = None
    azimuth_deg: float | None = None


@dataclass
class CutoutPixels:
    """A loaded cut-out cropped to its mask: BGR float32 [0, 1] (h, w, 3), alpha (h, w)."""

    color: np.ndarray
    alpha: np.ndarray


class CutoutLibrary:
    """Image + mask pairs grouped by class and instance; pixels load lazily (LRU cached)."""

    def __init__(self, items: Iterable[Cutout], cache_size: int = 128) -> None:
        self.items: tuple[Cutout, ...] = tuple(sorted(items, key=lambda c: str(c.image)))
        if not self.items:
            raise ValueError("a CutoutLibrary needs at least one image + mask pair")
        self._cache: OrderedDict[Path, CutoutPixels] = OrderedDict()
        self._cache_size = cache_size

    def __len__(self) -> int:
        return len(self.items)

    @property
    def classes(self) -> tuple[str, ...]:
        """Sorted class names."""
        return tuple(sorted({c.class_name for c in self.items}))

    def instances(self, class_name: str | None = None) -> tuple[str, ...]:
        """Sorted instance ids (of ``class_name`` when given)."""
        return tuple(sorted({c.instance for c in self.items if class_name in (None, c.class_name)}))

    def views(self, instance: str) -> tuple[Cutout, ...]:
        """All cut-outs of one instance, sorted by path."""
        views = tuple(c for c in self.items if c.instance == instance)
        if not views:
            raise KeyError(f"no cut-outs of instance {instance!r}")
        return views

    def load(self, cutout: Cutout) -> CutoutPixels:
        """Pixels of ``cutout``: cropped to the mask, blue-cloth fringe suppressed."""
        hit = self._cache.get(cutout.image)
        if hit is not None:
            self._cache.move_to_end(cutout.image)
            return hit
        pixels = _load_pixels(cutout.image, cutout.mask)
        self._cache[cutout.image] = pixels
        if len(self._cache) > self._cache_size:
            self._cache.popitem(last=False)
        return pixels

    @classmethod
    def from_pairs(cls, pairs: Sequence[tuple[Path, Path, str]]) -> CutoutLibrary:
        """From (image, mask, class_name) triples; the instance is the image's folder name."""
        return cls(Cutout(Path(i), Path(m), c, Path(i).parent.name) for i, m, c in pairs)

    @classmethod
    def from_folder(cls, root: str | Path, class_name: str | None = None) -> CutoutLibrary:
        """Every image under ``root`` that has ``masks/<same name>.png`` beside it.

        The class is ``class_name`` or else the first folder below ``root``; the instance is the
        image's own folder.
        """
        root = Path(root)
        items = []
        for image in sorted(root.rglob("*")):
            if image.suffix.lower() not in IMAGE_SUFFIXES or image.parent.name == "masks":
                continue
            mask = image.parent / "masks" / (image.stem + ".png")
            if not mask.is_file():
                continue
            rel = image.relative_to(root).parts
            name = class_name or (rel[0] if len(rel) > 1 else root.name)
            items.append(Cutout(image, mask, name, image.parent.name))
        if not items:
            raise FileNotFoundError(f"{root}: no images with masks/<name>.png beside them")
        return cls(items)


def load_eth80(
    root: str | Path,
    categories: Sequence[str] | None = None,
    instances: Sequence[str] | None = None,
) -> CutoutLibrary:
    """The ETH-80 subset under ``root`` (optionally only some categories / instances)."""
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: ETH-80 folder not found")
    items = []
    for image in sorted(root.glob("*/*/*.png")):
        category, instance = image.parts[-3], image.parts[-2]
        if categories is not None and category not in categories:
            continue
        if instances is not None and instance not in instances:
            continue
        match = _ETH80_NAME.match(image.stem)
        mask = image.parent / "masks" / image.name
        if match is None or not mask.is_file():
            continue
        items.append(
            Cutout(image, mask, category, instance, float(match["elev"]), float(match["azim"]))
        )
    if not items:
        raise FileNotFoundError(f"{root}: no ETH-80 images (<category>/<instance>/<name>.png)")
    return CutoutLibrary(items)


def _load_pixels(image_path: Path, mask_path: Path) -> CutoutPixels:
    image = cv2.imread(str(image_path), cv2.IMREAD_COLOR)
    mask = cv2.imread(str(mask_path), cv2.IMREAD_GRAYSCALE)
    if image is None or mask is None:
        raise FileNotFoundError(f"cannot read {image_path} or its mask {mask_path}")
    if mask.shape != image.shape[:2]:
        mask = cv2.resize(mask, (image.shape[1], image.shape[0]), interpolation=cv2.INTER_NEAREST)
    fg = (mask > 127).astype(np.uint8)
    fg = cv2.erode(fg, np.ones((3, 3), np.uint8))  # drop the cloth-coloured rim
    ys, xs = np.nonzero(fg)
    if ys.size == 0:
        raise ValueError(f"{mask_path}: empty mask")
    y0, y1 = max(0, ys.min() - 2), min(fg.shape[0], ys.max() + 3)
    x0, x1 = max(0, xs.min() - 2), min(fg.shape[1], xs.max() + 3)
    color = image[y0:y1, x0:x1].astype(np.float32) / 255.0
    alpha = cv2.GaussianBlur(fg[y0:y1, x0:x1].astype(np.float32), (3, 3), 0.7)
    rim = (alpha < 0.999) | (cv2.erode(fg[y0:y1, x0:x1], np.ones((5, 5), np.uint8)) == 0)
    bgr_max = np.maximum(color[..., 1], color[..., 2])
    color[..., 0] = np.where(rim, np.minimum(color[..., 0], bgr_max * 1.05), color[..., 0])
    return CutoutPixels(color, alpha)


def cutout_sprite(
    pixels: CutoutPixels,
    size_px: float,
    light: np.ndarray,
    paper_shading: float,
    mirror: bool = False,
) -> Sprite:
    """A :class:`~ml.objects.Sprite` from a cut-out, ``size_px`` along its longer side.

    The photo keeps its own shading; it is scaled to the scene's paper irradiance
    ``paper_shading`` and brightened a little on the side towards ``light`` (unit 3-vector,
    camera frame). ``mirror`` flips it left-right.
    """
    color, alpha = pixels.color, pixels.alpha
    if mirror:
        color, alpha = color[:, ::-1], alpha[:, ::-1]
    h, w = alpha.shape
    f = size_px / max(h, w)
    size = (max(1, round(w * f)), max(1, round(h * f)))
    interp = cv2.INTER_AREA if f < 1 else cv2.INTER_LINEAR
    premult = cv2.resize(np.ascontiguousarray(color * alpha[..., None]), size, interpolation=interp)
    a = np.clip(cv2.resize(np.ascontiguousarray(alpha), size, interpolation=interp), 0.0, 1.0)
    ys, xs = np.mgrid[0 : size[1], 0 : size[0]].astype(np.float32)
    toward = ((xs - size[0] / 2) * light[0] + (ys - size[1] / 2) * light[1]) / max(size)
    relight = paper_shading * (1.0 + 0.25 * toward)
    premult = premult * relight[..., None]
    origin = (size[0] / 2.0, size[1] / 2.0)
    return Sprite(premult.astype(np.float32), a.astype(np.float32), origin, 0.55 * max(size))
