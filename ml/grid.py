"""Pictures laid out as a grid: the one layout of the labelling contact sheet and the
detections sheet."""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np


def tile_grid(tiles: Sequence[np.ndarray], columns: int, gap: int = 0, fill: int = 0) -> np.ndarray:
    """``tiles`` (H x W x 3 uint8, the same width) row by row, ``columns`` to a row, each padded
    at the bottom to the tallest; ``gap`` px of ``fill`` between them and around the edge. A
    last row that is not full is filled with blank tiles. Returns one H x W x 3 uint8 array."""
    if not tiles:
        raise ValueError("a grid needs at least one tile")
    height, width = max(t.shape[0] for t in tiles), tiles[0].shape[1]
    rows = -(-len(tiles) // columns)
    grid = np.full((rows * (height + gap) + gap, columns * (width + gap) + gap, 3), fill, np.uint8)
    for i, tile in enumerate(tiles):
        r, c = divmod(i, columns)
        y, x = gap + r * (height + gap), gap + c * (width + gap)
        grid[y : y + tile.shape[0], x : x + tile.shape[1]] = tile
    return grid
