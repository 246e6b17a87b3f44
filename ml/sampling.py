"""Evenly spaced picks from an ordered list: manifests list images class by class and capture
sessions go round the object, so every part of the list is sampled."""

from __future__ import annotations

from collections.abc import Sequence
from typing import TypeVar

T = TypeVar("T")


def evenly_spaced(items: Sequence[T], n: int) -> list[T]:
    """``n`` of ``items``, from the first on and spaced evenly over all of them; every item when
    there are no more than ``n``, none when ``n <= 0``."""
    items = list(items)
    if n <= 0:
        return []
    if n >= len(items):
        return items
    step = len(items) / n
    return [items[int(i * step)] for i in range(n)]
