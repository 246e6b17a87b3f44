"""Flow tests: a real Prefect API (prefect_test_harness) and tiny real workspaces."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

from tests.flows.tiny import TINY_PARAMS


@pytest.fixture(scope="session")
def prefect_api():
    from prefect.testing.utilities import prefect_test_harness

    with prefect_test_harness(server_startup_timeout=90):
        yield


@pytest.fixture(scope="session")
def initialised_template(tmp_path_factory, prefect_api) -> Path:
    """One tiny workspace, initialised by the real init flow (git, DVC, MLflow, seed)."""
    from flows.init_workspace import init_workspace

    root = tmp_path_factory.mktemp("template") / "ws"
    root.mkdir()
    (root / "params.yaml").write_text(yaml.safe_dump(TINY_PARAMS))
    init_workspace(str(root))
    return root


def _copy(template: Path, root: Path) -> Path:
    shutil.copytree(template, root, symlinks=True)
    return root


@pytest.fixture
def workspace(initialised_template, tmp_path) -> Path:
    """A private copy of the initialised tiny workspace."""
    return _copy(initialised_template, tmp_path / "ws")


@pytest.fixture(scope="session")
def prefect_api_url(prefect_api) -> str:
    """The test Prefect server's URL, for ``objreg`` subprocesses (saves each one starting its
    own temporary server)."""
    from prefect.settings import PREFECT_API_URL

    return str(PREFECT_API_URL.value())


@pytest.fixture(scope="session")
def trained_template(initialised_template, tmp_path_factory) -> Path:
    """The tiny workspace with a base champion (v1), registration-sized params, gates open and
    one service retry: base training once for all the learn-flow tests."""
    from flows.base_training import base_training
    from tests.flows.learning import LEARN, OPEN_GATES, set_params

    root = _copy(initialised_template, tmp_path_factory.mktemp("trained") / "ws")
    set_params(root, {**LEARN, **OPEN_GATES, "workspace": {"service_retries": 1}})
    base_training(str(root), time_budget_s=3.0)
    return root


@pytest.fixture
def trained(trained_template, tmp_path) -> Path:
    """A private copy of the trained template."""
    return _copy(trained_template, tmp_path / "trained")


@pytest.fixture(scope="module")
def services(tmp_path_factory):
    """``objreg services`` of the test file's own (PostgreSQL, MLflow and Prefect servers on
    loopback), stopped after its last test: a :class:`tests.flows.plant.Plant`."""
    from tests.flows.plant import Plant

    plant = Plant.up(tmp_path_factory.mktemp("services"))
    yield plant
    plant.objreg("services", "down", "--dir", str(plant.folder))
