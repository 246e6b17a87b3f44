"""Fixtures for the labelling tests: small simulated capture sessions (cached per test run)."""

from __future__ import annotations

import pytest

from ml.config import SimParams

SMALL = SimParams(image_width=192, image_height=144)


@pytest.fixture(scope="session")
def sim_sessions(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Three tiny capture sessions (3 views a side) of kinds the base classes do not hold."""
    from ml.sim import capture_session

    root = tmp_path_factory.mktemp("sessions")
    return {
        kind: capture_session(root / kind, kind, SMALL, seed=7, views_per_side=3)
        for kind in ("orange", "mug", "gear")
    }


def _truth_of(session) -> dict[str, tuple[int, int, int, int]]:
    gt = session.ground_truth()
    return {str(session.root / f): (int(a), int(b), int(c), int(d))
            for f, a, b, c, d in zip(gt.file, gt.x1, gt.y1, gt.x2, gt.y2, strict=True)}


@pytest.fixture(scope="session")
def truth_of():
    """``truth_of(session)`` -> {image path: true box} (the simulator's ground truth)."""
    return _truth_of
