"""Seeded random generators: every random draw in ``ml.sim`` comes from one of these.

No global RNG is touched. A generator is derived from ``(seed, *keys)`` through
:class:`numpy.random.SeedSequence`, so image ``i`` of a dataset depends only on the seed and ``i``
(not on how many images came before it), and two keys never share a stream.
"""

from __future__ import annotations

import zlib

import numpy as np


def _word(key: int | str) -> int:
    if isinstance(key, str):
        return zlib.crc32(key.encode("utf-8"))
    key = int(key)
    return 2 * key if key >= 0 else -2 * key - 1  # negative ints map to distinct odd words


def make_rng(seed: int, *keys: int | str) -> np.random.Generator:
    """A fresh ``numpy.random.Generator`` for ``seed`` and a path of ``keys`` (ints or strings)."""
    return np.random.default_rng(np.random.SeedSequence([_word(seed), *(_word(k) for k in keys)]))


def child_seed(rng: np.random.Generator) -> int:
    """A 63-bit seed drawn from ``rng`` (for objects that must re-create their own stream)."""
    return int(rng.integers(0, 2**63 - 1))
