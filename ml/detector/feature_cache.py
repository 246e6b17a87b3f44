"""A bounded, self-checking store of a frozen body's feature maps, per image and orientation.

Keys: the body's fingerprint (:func:`~ml.detector.features.body_fingerprint`: weights,
resize, normalisation), the image file's sha256 and whether the image was mirrored. The
fingerprint rather than a model version: while registrations keep the body frozen, every
version since the base model shares one body, and its maps stay valid across promotions.

Layout: ``<folder>/<fingerprint[:16]>/<sha[:2]>/<sha>-<0|1>.pt``, each a ``torch.save`` of
plain types and float32 tensors (read back with ``weights_only=True``). An entry that does not
load, names another body or image, or whose maps have the wrong number, channels or size for
this body is deleted, counted in ``stats["rebuilt"]`` and computed again: it is never used.
Deleting the folder is always safe. :meth:`FeatureStore.trim` keeps it under ``max_mb``,
removing the least recently used entries first.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import tempfile
from collections import Counter
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path

import torch
from torch import nn

from ml.detector.features import BodyFeatures, body_fingerprint, compute_body_features
from ml.image_io import read_image

log = logging.getLogger(__name__)

FORMAT = "objreg-body-features"
_PROBE_SIDE = 64  # a multiple of every body stride up to 64


@contextlib.contextmanager
def _evaluating(*modules: nn.Module):
    """Eval mode (BatchNorm statistics untouched, no resize draw) and no gradients, restored after."""
    modes = [m.training for m in modules]
    for m in modules:
        m.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        for m, mode in zip(modules, modes, strict=True):
            m.train(mode)


@dataclass(frozen=True)
class _BodyShape:
    names: tuple[str, ...]
    channels: tuple[int, ...]
    strides: tuple[int, ...]


def _probe(model: nn.Module) -> _BodyShape:
    device = next(model.parameters()).device
    with _evaluating(model.backbone.body):
        output = model.backbone.body(torch.zeros(1, 3, _PROBE_SIDE, _PROBE_SIDE, device=device))
    items = list(output.items()) if isinstance(output, dict) else [(str(i), m) for i, m in enumerate(output)]
    return _BodyShape(tuple(n for n, _ in items), tuple(int(m.shape[1]) for _, m in items),
                      tuple(_PROBE_SIDE // int(m.shape[-1]) for _, m in items))


class FeatureStore:
    """Body maps of ``model``'s body, computed on a miss and kept in memory and on disk.

    Args:
        model: a detector with a body + FPN backbone (its body must stay unchanged while the
            store is used: the fingerprint is taken once, here).
        folder: the cache root (None: memory only).
        max_mb: :meth:`trim`'s bound on the root's size.
    """

    def __init__(self, model: nn.Module, folder: Path | None, max_mb: float = 1024.0) -> None:
        self.model = model
        self.fingerprint = body_fingerprint(model)
        self.root = Path(folder) if folder is not None else None
        self.max_bytes = int(max_mb * 2**20)
        self.shape = _probe(model)
        self.stats: Counter[str] = Counter()  # hits (memory or disk), computed, rebuilt
        self._memory: dict[tuple[str, bool], BodyFeatures] = {}
        self._write_failed = False

    # -- lookup ------------------------------------------------------------------------------
    def get(self, sha256: str, image: Path | torch.Tensor, mirrored: bool = False) -> BodyFeatures:
        """The maps of the image with content hash ``sha256`` (``image``: its file, or its
        ``[3, H, W]`` tensor, read only on a miss), mirrored left-right when ``mirrored``."""
        key = (sha256, bool(mirrored))
        if key in self._memory:
            self.stats["hits"] += 1
            return self._memory[key]
        entry = self._load(*key)
        if entry is None:
            entry = self._compute(image, mirrored)
            self._save(sha256, mirrored, entry)
            self.stats["computed"] += 1
        else:
            self.stats["hits"] += 1
        self._memory[key] = entry
        return entry

    def warm(self, images: Mapping[str, Path], mirrored: Iterable[bool] = (False,),
             progress=None) -> int:
        """Make sure every ``sha256 -> file`` of ``images`` is stored, in each orientation;
        returns how many maps were computed. ``progress(done, total)`` as it goes."""
        before = self.stats["computed"]
        orientations = list(mirrored)
        total = len(images) * len(orientations)
        for i, (sha, path) in enumerate(images.items()):
            for j, flip in enumerate(orientations):
                self.get(sha, path, flip)
                if progress is not None:
                    progress(i * len(orientations) + j + 1, total)
        self._memory.clear()  # warming is for later runs: keep the memory small
        return self.stats["computed"] - before

    def _compute(self, image: Path | torch.Tensor, mirrored: bool) -> BodyFeatures:
        tensor = read_image(image) if isinstance(image, str | Path) else image
        if mirrored:
            tensor = tensor.flip(-1)
        device = next(self.model.parameters()).device
        with _evaluating(self.model.transform, self.model.backbone.body):
            (features,) = compute_body_features(self.model, [tensor.to(device)])
        return features.to("cpu")

    # -- disk --------------------------------------------------------------------------------
    def _path(self, sha256: str, mirrored: bool) -> Path | None:
        if self.root is None:
            return None
        return self.root / self.fingerprint[:16] / sha256[:2] / f"{sha256}-{int(mirrored)}.pt"

    def _load(self, sha256: str, mirrored: bool) -> BodyFeatures | None:
        path = self._path(sha256, mirrored)
        if path is None or not path.is_file():
            return None
        try:
            saved = torch.load(path, map_location="cpu", weights_only=True)
            entry = self._checked(saved, sha256, mirrored)
        except Exception as err:  # a truncated or foreign file: rebuilt, never used
            log.warning("feature cache entry %s is unusable (%s): computing it again", path.name, err)
            self.stats["rebuilt"] += 1
            path.unlink(missing_ok=True)
            return None
        with contextlib.suppress(OSError):
            os.utime(path)  # recently used: trim keeps it
        return entry

    def _checked(self, saved: dict, sha256: str, mirrored: bool) -> BodyFeatures:
        """The entry, after checking it belongs here and fits this body (ValueError if not)."""
        expected = {"format": FORMAT, "fingerprint": self.fingerprint, "sha256": sha256,
                    "mirrored": bool(mirrored), "names": list(self.shape.names)}
        for key, value in expected.items():
            if saved.get(key) != value:
                raise ValueError(f"{key} is {saved.get(key)!r}, expected {value!r}")
        padded = tuple(int(v) for v in saved["padded_size"])
        maps = tuple(saved["maps"])
        if len(maps) != len(self.shape.channels):
            raise ValueError(f"{len(maps)} maps, the body has {len(self.shape.channels)}")
        for m, channels, stride in zip(maps, self.shape.channels, self.shape.strides, strict=True):
            want = (channels, math.ceil(padded[0] / stride), math.ceil(padded[1] / stride))
            if not isinstance(m, torch.Tensor) or tuple(m.shape) != want or m.dtype != torch.float32:
                raise ValueError(f"a map is {getattr(m, 'shape', type(m))}, expected {want}")
            if not bool(torch.isfinite(m).all()):
                raise ValueError("a map holds non-finite values")
        image_size = tuple(int(v) for v in saved["image_size"])
        if not all(0 < s <= p for s, p in zip(image_size, padded, strict=True)):
            raise ValueError(f"image size {image_size} does not fit the padded size {padded}")
        return BodyFeatures(tuple(saved["names"]), maps, image_size, padded,
                            tuple(int(v) for v in saved["original_size"]))

    def _save(self, sha256: str, mirrored: bool, entry: BodyFeatures) -> None:
        path = self._path(sha256, mirrored)
        if path is None or self._write_failed:
            return
        payload = {"format": FORMAT, "fingerprint": self.fingerprint, "sha256": sha256,
                   "mirrored": bool(mirrored), "names": list(entry.names), "maps": list(entry.maps),
                   "image_size": list(entry.image_size), "padded_size": list(entry.padded_size),
                   "original_size": list(entry.original_size)}
        tmp: str | None = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            # Temp file + rename: a reader sees a whole entry or none. No fsync: a lost entry is
            # only computed again.
            fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent)
            with os.fdopen(fd, "wb") as handle:
                torch.save(payload, handle)
            os.replace(tmp, path)
        except OSError as err:
            self._write_failed = True
            log.warning("feature cache not written (%s): going on without storing", err)
            if tmp is not None:
                with contextlib.suppress(OSError):
                    Path(tmp).unlink(missing_ok=True)

    def trim(self) -> int:
        """Remove the least recently used entries (any body) until the root is within
        ``max_mb``; returns how many were removed."""
        if self.root is None or not self.root.is_dir():
            return 0
        files = []
        for path in self.root.rglob("*.pt"):
            with contextlib.suppress(OSError):
                stat = path.stat()
                files.append((stat.st_mtime, stat.st_size, path))
        total = sum(size for _, size, _ in files)
        removed = 0
        for _, size, path in sorted(files, key=lambda f: f[0]):
            if total <= self.max_bytes:
                break
            with contextlib.suppress(OSError):
                path.unlink()
                total -= size
                removed += 1
        return removed


@dataclass(frozen=True)
class FeatureSource:
    """Which images a dataset serves as cached body maps instead of pixels.

    ``sha_of`` maps a data-relative image path to its sha256 (its keys are the images served
    from ``store``); ``hflip`` is the probability of the mirrored maps (training's flip, exact:
    the mirrored image's own maps; scale and colour augmentations do not apply to them).
    """

    store: FeatureStore
    sha_of: Mapping[str, str]
    hflip: float = 0.0

    def covers(self, image: str) -> bool:
        return image in self.sha_of
