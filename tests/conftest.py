"""Shared fixtures: where ../shared/data is, and a real MLflow sqlite store."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

REPO_ROOT = Path(__file__).resolve().parents[1]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"

# Two pytest-xdist workers share 2 cores: a torch or OpenMP pool of a thread a core in each
# (and in every objreg subprocess they start) oversubscribes them. Set before torch is imported.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("MLFLOW_DISABLE_TELEMETRY", "true")
os.environ.setdefault("OBJREG_NO_PROGRESS", "1")
os.environ.setdefault("PREFECT_SERVER_ANALYTICS_ENABLED", "false")
os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")


def shared_data(*parts: str) -> Path:
    """A path under ../shared/data, or skip the test with the reason when it is absent."""
    path = SHARED_DATA.joinpath(*parts)
    if not path.exists():
        pytest.skip(f"real image data not available: {path} is absent")
    return path


@pytest.fixture(scope="session")
def mlflow_uri(tmp_path_factory: pytest.TempPathFactory) -> str:
    """One migrated sqlite store for the session (creating one costs seconds)."""
    from ml.tracking import ensure_store

    uri = f"sqlite:///{tmp_path_factory.mktemp('mlflow') / 'mlflow.db'}"
    ensure_store(uri)
    return uri


@pytest.fixture(scope="session")
def sim_sessions(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """Three tiny capture sessions (3 views a side) of kinds the base classes do not hold."""
    from ml.config import SimParams
    from ml.sim import capture_session

    small = SimParams(image_width=192, image_height=144)
    root = tmp_path_factory.mktemp("sessions")
    return {kind: capture_session(root / kind, kind, small, seed=7, views_per_side=3)
            for kind in ("orange", "mug", "gear")}

