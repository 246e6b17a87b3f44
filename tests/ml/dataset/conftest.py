"""Fixtures for the dataset registry: tiny images, and real git + DVC workspaces.

Building an initialised workspace costs a few DVC calls (~1 s each), so one template is built
per session and copied for every test that needs one.
"""

from __future__ import annotations

import hashlib
import shutil
from collections.abc import Callable
from pathlib import Path

import cv2
import numpy as np
import pytest
import yaml

from ml.config import Params
from ml.workspace import Workspace

REPO_ROOT = Path(__file__).resolve().parents[3]
SHARED_DATA = REPO_ROOT.parent / "shared" / "data"


def write_image(path: Path, width: int = 64, height: int = 48, seed: int = 0) -> Path:
    """A small random image (PNG or JPEG by suffix); distinct seeds give distinct bytes."""
    rng = np.random.default_rng(seed)
    pixels = rng.integers(0, 256, size=(height, width, 3), dtype=np.uint8)
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), pixels)
    return path


def tree_hashes(folder: Path) -> dict[str, str]:
    """Relative path -> sha256 of every file below ``folder``."""
    return {p.relative_to(folder).as_posix(): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(folder.rglob("*")) if p.is_file()}


def new_workspace(root: Path, **workspace_params: object) -> Workspace:
    raw = Params().model_dump()
    raw["workspace"].update(workspace_params)
    root.mkdir(parents=True, exist_ok=True)
    (root / "params.yaml").write_text(yaml.safe_dump(raw), encoding="utf-8")
    return Workspace(root)


@pytest.fixture
def image_factory() -> Callable[..., Path]:
    """``image_factory(path, width=64, height=48, seed=0) -> path``."""
    return write_image


@pytest.fixture
def hash_tree() -> Callable[[Path], dict[str, str]]:
    """``hash_tree(folder) -> {relative path: sha256}``."""
    return tree_hashes


@pytest.fixture
def workspace_factory() -> Callable[..., Workspace]:
    """``workspace_factory(root, **workspace_params) -> Workspace`` (params.yaml only)."""
    return new_workspace


@pytest.fixture(scope="session")
def workspace_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    from ml.dataset.versioning import DataRepo

    ws = new_workspace(tmp_path_factory.mktemp("template") / "ws", service_retries=1)  # 1 s backoff
    DataRepo(ws, ws.load_params().workspace).init()
    return ws.root


@pytest.fixture
def workspace(workspace_template: Path, tmp_path: Path) -> Workspace:
    """A fresh copy of the initialised template (git repo, DVC, local remote, data: init)."""
    root = tmp_path / "ws"
    shutil.copytree(workspace_template, root, symlinks=True)
    return Workspace(root)


@pytest.fixture
def repo(workspace: Workspace):
    from ml.dataset.versioning import DataRepo

    return DataRepo(workspace, workspace.load_params().workspace)


@pytest.fixture
def shared_data() -> Path:
    if not SHARED_DATA.exists():
        pytest.skip(f"real image data not available: {SHARED_DATA} is absent")
    return SHARED_DATA
