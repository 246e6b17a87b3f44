"""Fixtures for the labelling tests (the capture sessions, ``sim_sessions``, are tests/conftest.py's)."""

from __future__ import annotations

import pytest


def _truth_of(session) -> dict[str, tuple[int, int, int, int]]:
    gt = session.ground_truth()
    return {str(session.root / f): (int(a), int(b), int(c), int(d))
            for f, a, b, c, d in zip(gt.file, gt.x1, gt.y1, gt.x2, gt.y2, strict=True)}


@pytest.fixture(scope="session")
def truth_of():
    """``truth_of(session)`` -> {image path: true box} (the simulator's ground truth)."""
    return _truth_of
