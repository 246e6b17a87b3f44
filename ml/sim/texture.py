"""Procedural noise: solid (3D) value noise for object surfaces, 2D value noise for the paper."""

from __future__ import annotations

import cv2
import numpy as np


class Noise3:
    """Smooth 3D value noise on a periodic lattice; ``noise(points, freq)`` is in about [-1, 1].

    ``points`` is (M, 3) in object units; ``freq`` lattice cells per unit. The lattice comes from
    ``rng`` once, so an object instance keeps its pattern in every view.
    """

    def __init__(self, rng: np.random.Generator, size: int = 24) -> None:
        self.size = size
        self.grid = (rng.random(size**3, dtype=np.float32) * 2.0 - 1.0).astype(np.float32)
        self.offsets = rng.random((16, 3)) * size

    def __call__(self, points: np.ndarray, freq: float, octave: int = 0) -> np.ndarray:
        n = self.size
        x = points * freq + self.offsets[octave % 16]
        i0 = np.floor(x)
        f = x - i0
        f = f * f * (3.0 - 2.0 * f)
        i0 = i0.astype(np.int64) % n
        i1 = (i0 + 1) % n
        out = np.zeros(points.shape[0], dtype=np.float64)
        for cx in (0, 1):
            ix, wx = (i1[:, 0], f[:, 0]) if cx else (i0[:, 0], 1 - f[:, 0])
            for cy in (0, 1):
                iy, wy = (i1[:, 1], f[:, 1]) if cy else (i0[:, 1], 1 - f[:, 1])
                for cz in (0, 1):
                    iz, wz = (i1[:, 2], f[:, 2]) if cz else (i0[:, 2], 1 - f[:, 2])
                    out += self.grid[(ix * n + iy) * n + iz] * (wx * wy * wz)
        return out

    def fbm(self, points: np.ndarray, freq: float, octaves: int = 3) -> np.ndarray:
        """Sum of ``octaves`` octaves (each twice the frequency, half the amplitude)."""
        total = np.zeros(points.shape[0])
        amp, norm = 1.0, 0.0
        for k in range(octaves):
            total += amp * self(points, freq * 2**k, octave=k)
            norm += amp
            amp *= 0.5
        return total / norm


def smoothstep(e0: float, e1: float, x: np.ndarray) -> np.ndarray:
    """Hermite step from 0 (x <= e0) to 1 (x >= e1)."""
    t = np.clip((x - e0) / (e1 - e0), 0.0, 1.0)
    return t * t * (3.0 - 2.0 * t)


def value_noise_2d(
    rng: np.random.Generator, shape: tuple[int, int], cells: tuple[int, int]
) -> np.ndarray:
    """(H, W) float32 smooth noise in about [-1, 1]: a random (rows, cols) grid, resized."""
    gh, gw = max(2, cells[0]), max(2, cells[1])
    grid = rng.random((gh, gw), dtype=np.float32) * 2.0 - 1.0
    return cv2.resize(grid, (shape[1], shape[0]), interpolation=cv2.INTER_CUBIC)


def mix(a: np.ndarray, b: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Per-pixel blend of colours: ``a`` (M,3)|(3,), ``b`` (M,3)|(3,), weight ``t`` (M,)."""
    t = np.asarray(t)[:, None]
    return np.asarray(a) * (1.0 - t) + np.asarray(b) * t
