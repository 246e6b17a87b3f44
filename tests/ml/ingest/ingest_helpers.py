"""Helpers for the ingest tests: real capture sessions from the simulator, real bad files."""

from __future__ import annotations

import hashlib
import os
import shutil
from pathlib import Path

import cv2
import numpy as np

from ml.config import IngestParams, SimParams
from ml.sim import capture_session

VIEWS = 10  # per side: a small but real session (576 x 432, the default cell)


def render_session(out: Path, kind: str = "kiwi", seed: int = 0, views: int = VIEWS) -> Path:
    """A simulated capture session (front/, back/, empty.png, poses.csv) under ``out``."""
    capture_session(out, kind, SimParams(), seed=seed, views_per_side=views)
    return out


def copy_session(template: Path, dst: Path) -> Path:
    shutil.copytree(template, dst, symlinks=True)
    return dst


def tree_digest(root: Path) -> dict[str, str]:
    """{relative path: sha256 or 'link -> target'} of everything under ``root`` (links unread)."""
    out = {}
    for dirpath, dirnames, filenames in os.walk(root):
        for name in sorted(dirnames + filenames):
            path = Path(dirpath) / name
            rel = str(path.relative_to(root))
            if path.is_symlink():
                out[rel] = f"link -> {os.readlink(path)}"
            elif path.is_file():
                out[rel] = hashlib.sha256(path.read_bytes()).hexdigest()
            elif not path.is_dir():
                out[rel] = "special"
    return out


def params(**overrides) -> IngestParams:
    return IngestParams(**overrides)


def good_view(template: Path, k: int = 0) -> np.ndarray:
    """A real view of the session (BGR uint8)."""
    return cv2.imread(str(template / "front" / f"front_{k:03d}.jpg"))


def textured(width: int = 320, height: int = 240, seed: int = 0) -> np.ndarray:
    """A sharp, well exposed BGR picture: shapes on a noisy light background."""
    rng = np.random.default_rng(seed)
    image = np.clip(rng.normal(180, 25, (height, width, 3)), 0, 255).astype(np.uint8)
    for _ in range(6):
        x, y = int(rng.integers(0, width)), int(rng.integers(0, height))
        colour = tuple(int(c) for c in rng.integers(0, 255, 3))
        cv2.circle(image, (x, y), int(rng.integers(8, 40)), colour, -1)
    return image
