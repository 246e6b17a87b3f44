"""Flow tests: a real Prefect API (prefect_test_harness) and tiny real workspaces."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
import yaml

TINY_PARAMS = {
    "seed": {"classes": ["apple", "lime"], "instances_per_class": 6, "unknown_kinds": 2,
             "unknown_images_per_kind": 1, "test_fraction": 0.25},
    "sim": {"image_width": 160, "image_height": 120},
    "model": {"min_size": 96, "max_size": 128, "head_channels": 16,
              "rpn_pre_nms_top_n_train": 100, "rpn_post_nms_top_n_train": 50,
              "rpn_pre_nms_top_n_test": 50, "rpn_post_nms_top_n_test": 25,
              "box_batch_size_per_image": 16, "rpn_batch_size_per_image": 32},
    "train": {"time_budget_s": 6.0, "batch_size": 2, "warmup_steps": 2, "eval_every_s": 3.0,
              "checkpoint_every_s": 3.0},
    "registry": {"base_min_map50": 0.0},
}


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


@pytest.fixture
def workspace(initialised_template, tmp_path) -> Path:
    """A private copy of the initialised tiny workspace."""
    root = tmp_path / "ws"
    shutil.copytree(initialised_template, root, symlinks=True)
    return root
