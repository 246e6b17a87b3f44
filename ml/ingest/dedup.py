"""Duplicate views: the same picture twice (a frame sent again, a copied or re-saved file).

Two stages, against the views accepted so far (first one wins):

1. identical bytes (sha256), or
2. a perceptual hash (``imagehash.phash``, 256 bits) within ``duplicate_max_distance`` bits
   **and** the 64 x 64 grey thumbnails within ``duplicate_max_diff`` grey levels at every
   pixel once their median difference is removed (so a re-encoded, resized or re-exposed copy
   still matches).

The second test is there because the hash alone cannot tell two real views apart when the
object is small on a plain work area: on the calibration sessions distinct views came within
0 bits of each other with a 64-bit hash and within 6 of 256 bits, while their thumbnails still
differed by >= 38 grey levels where the object moved.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import cv2
import imagehash
import numpy as np
from PIL import Image

HASH_SIZE = 16  # 16 x 16 = 256-bit pHash
THUMB_SIDE = 64


@dataclass(frozen=True)
class Fingerprint:
    """What duplicates are found by: sha256 of the file, pHash bits, grey thumbnail."""

    sha256: str
    bits: np.ndarray  # bool, HASH_SIZE**2
    thumb: np.ndarray  # float32 THUMB_SIDE x THUMB_SIDE

    @property
    def phash(self) -> str:
        """The pHash as hex (``imagehash`` notation)."""
        return str(imagehash.ImageHash(self.bits.reshape(HASH_SIZE, HASH_SIZE)))


def fingerprint(work_bgr: np.ndarray, sha256: str) -> Fingerprint:
    """The :class:`Fingerprint` of a BGR uint8 (work-size) image whose file hashes to ``sha256``."""
    grey = cv2.cvtColor(work_bgr, cv2.COLOR_BGR2GRAY)
    thumb = cv2.resize(grey, (THUMB_SIDE, THUMB_SIDE), interpolation=cv2.INTER_AREA)
    # pHash reads a 4 * HASH_SIZE square: the thumbnail already is one
    bits = imagehash.phash(Image.fromarray(thumb), hash_size=HASH_SIZE).hash.reshape(-1)
    return Fingerprint(sha256, bits.astype(bool), thumb.astype(np.float32))


@dataclass
class DuplicateIndex:
    """The accepted views' fingerprints; :meth:`find` names the first one a new view repeats."""

    max_distance: int
    max_diff: float
    names: list[str] = field(default_factory=list)
    prints: list[Fingerprint] = field(default_factory=list)

    def find(self, fp: Fingerprint) -> str | None:
        """The reason ``fp`` is a duplicate of an accepted view, or None."""
        for name, other in zip(self.names, self.prints, strict=True):
            if other.sha256 == fp.sha256:
                return f"duplicate of {name} (identical bytes)"
        if not self.prints:
            return None
        bits = np.stack([p.bits for p in self.prints])
        distances = np.count_nonzero(bits != fp.bits, axis=1)
        for k in np.flatnonzero(distances <= self.max_distance):
            diff = self.prints[k].thumb - fp.thumb
            worst = float(np.abs(diff - np.median(diff)).max())
            if worst <= self.max_diff:
                return (f"duplicate of {self.names[k]} (pHash distance {distances[k]}/256, "
                        f"thumbnails within {worst:.0f} grey levels)")
        return None

    def add(self, name: str, fp: Fingerprint) -> None:
        self.names.append(name)
        self.prints.append(fp)
