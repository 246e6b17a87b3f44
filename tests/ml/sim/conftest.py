"""Fixtures for the simulated cell: tiny image sizes so every test renders in milliseconds."""

from __future__ import annotations

import hashlib
from pathlib import Path

import pytest

from ml.config import SimParams

ETH80 = Path(__file__).resolve().parents[3] / ".." / "shared" / "data" / "eth80"


def tiny(**overrides) -> SimParams:
    """SimParams for 160 x 120 images with 3 views per side (overrides allowed)."""
    values = {"image_width": 160, "image_height": 120, "views_per_side": 3}
    values.update(overrides)
    return SimParams(**values)


def plain(**overrides) -> SimParams:
    """A tiny cell with every nuisance switched off: flat light, no noise, blur or shadow."""
    values = {
        "shadow_strength": 0.0,
        "light_gradient": 0.0,
        "vignetting": 0.0,
        "noise_sigma": 0.0,
        "blur_max": 0.0,
        "exposure_jitter": 0.0,
        "paper_sheen": 0.0,
        "paper_texture": 0.0,
        "tilt_max": 0.0,
    }
    values.update(overrides)
    return tiny(**values)


def tree_digest(root: Path) -> dict[str, str]:
    """{relative path: sha256} of every file under ``root``."""
    return {
        str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
        for p in sorted(root.rglob("*"))
        if p.is_file()
    }


@pytest.fixture
def sim() -> SimParams:
    return tiny()


@pytest.fixture
def eth80() -> Path:
    """The ETH-80 subset beside the repository, or skip."""
    if not (ETH80 / "boxes.csv").is_file():
        pytest.skip(f"real image data not available: {ETH80.resolve()} is absent")
    return ETH80.resolve()
